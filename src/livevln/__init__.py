"""livevln: a runtime that keeps vision-language navigation robots moving while they think."""

__version__ = "0.1.0"

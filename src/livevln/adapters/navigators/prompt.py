"""The prompt of a chat navigator: a template file whose ``$fields`` each request fills in.

A template is ``string.Template`` text (``$instruction`` or ``${instruction}``; ``$$`` is a
dollar sign), read once when the navigator is configured. Its fields are ``FIELDS``; a template
that names another one, or leaves out ``$instruction``, is refused when it is read, in one line
that lists the known fields. The default (``prompts/navida.txt``) is NaVIDA's prompt with the
instruction on a line of its own, so that it never runs into the question after it.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from pathlib import Path

from livevln.core.errors import ConfigError

FIELDS = {
    "instruction": "the episode's instruction, surrounding whitespace removed",
    "history": "how many earlier frames of the episode come with this request",
    "round": "the request's round: how many came before it this episode (0 for the first)",
    "pending": "the committed units still to run, in the grammar's syntax (\"\" when none)",
    "grammar": "the answer's syntax in a sentence (the grammar's description)",
}
"""What a template may name, and what each is filled with."""

DEFAULT_TEMPLATE = Path(__file__).with_name("prompts") / "navida.txt"

MAX_TEMPLATE_BYTES = 64 * 1024
"""Largest template read: a prompt is a few hundred bytes; more is the wrong file."""


@dataclass(frozen=True, slots=True)
class PromptFields:
    """What one request fills a template with (the fields of ``FIELDS``)."""

    instruction: str
    history: int = 0
    round: int = 0
    pending: str = ""
    grammar: str = ""


@dataclass(frozen=True, slots=True)
class PromptTemplate:
    """A checked template and the file it came from."""

    text: str
    source: str = "(text)"

    def __post_init__(self) -> None:
        template = string.Template(self.text)
        where = f"prompt template {self.source}"
        if not template.is_valid():
            raise ConfigError(f"{where}: a $ that starts no field (write $$ for a dollar "
                              f"sign); known fields: {known_fields()}")
        unknown = sorted(set(template.get_identifiers()) - set(FIELDS))
        if unknown:
            raise ConfigError(f"{where}: unknown field ${unknown[0]}; known fields: "
                              f"{known_fields()}")
        if "instruction" not in template.get_identifiers():
            raise ConfigError(f"{where}: no $instruction (the model would not know the task); "
                              f"known fields: {known_fields()}")

    def render(self, fields: PromptFields) -> str:
        """The prompt text of one request."""
        return string.Template(self.text).substitute(
            instruction=fields.instruction.strip(), history=str(fields.history),
            round=str(fields.round), pending=fields.pending, grammar=fields.grammar)


def known_fields() -> str:
    return ", ".join(f"${name}" for name in FIELDS)


def load_template(path: str | Path | None = None) -> PromptTemplate:
    """The template in ``path`` (UTF-8 text; its final newline dropped), or the default one.
    Raises ConfigError naming the file and what is wrong with it."""
    file = DEFAULT_TEMPLATE if path is None or str(path) == "" else Path(path)
    try:
        with file.open("rb") as handle:
            raw = handle.read(MAX_TEMPLATE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"prompt template {file}: cannot read it "
                          f"({exc.strerror or type(exc).__name__})") from None
    if len(raw) > MAX_TEMPLATE_BYTES:
        raise ConfigError(f"prompt template {file}: larger than {MAX_TEMPLATE_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"prompt template {file}: not UTF-8 text") from None
    text = text.removesuffix("\n").removesuffix("\r")
    if not text.strip():
        raise ConfigError(f"prompt template {file}: empty")
    return PromptTemplate(text, str(file))

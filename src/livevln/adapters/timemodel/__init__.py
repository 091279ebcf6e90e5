"""Time models for simulation: profiles of latency and unit durations, shipped as TOML."""

from livevln.adapters.timemodel.profile import (
    HARSH_PROFILES,
    PAPER_PROFILES,
    Distribution,
    Profile,
    ProfileTiming,
    builtin_profiles,
    load_profile,
    parse_profile,
)
from livevln.core.errors import ProfileError

__all__ = [
    "HARSH_PROFILES",
    "PAPER_PROFILES",
    "Distribution",
    "Profile",
    "ProfileError",
    "ProfileTiming",
    "builtin_profiles",
    "load_profile",
    "parse_profile",
]

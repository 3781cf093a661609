"""The two run profiles every command knows, one definition: "default" (the sizes of the
committed artefacts and of the README's numbers) and "quick" (CI's: small sets, short
runs). `--quick` on any command means `QUICK`; each learner keys its own sizes by these
names, and the suite's set sizes are here."""

from __future__ import annotations

from typing import Any

__all__ = ["DEFAULT", "NAMES", "QUICK", "name", "suite_sizes"]

DEFAULT = "default"
QUICK = "quick"
NAMES = (DEFAULT, QUICK)
# HarnessConfig's set sizes per profile: the quick ones are a prefix of every frozen set.
_SUITE_SIZES: dict[str, dict[str, int]] = {
    DEFAULT: {},
    QUICK: {"n_random_smooth": 2, "n_point_to_point": 2, "n_perturbed": 2},
}


def name(quick: bool) -> str:
    """The profile a command's `--quick` flag selects."""
    return QUICK if quick else DEFAULT


def suite_sizes(profile: str | bool) -> dict[str, Any]:
    """`HarnessConfig` keyword arguments of the profile's set sizes (`profile`: a name, or
    a command's `--quick` flag)."""
    key = name(profile) if isinstance(profile, bool) else profile
    if key not in _SUITE_SIZES:
        raise ValueError(f"no profile {profile!r}; choose one of {', '.join(NAMES)}")
    return dict(_SUITE_SIZES[key])

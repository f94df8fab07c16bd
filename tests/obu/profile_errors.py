"""The error a vehicle profile file fails with (the profile tests' shared helper)."""

from __future__ import annotations

from pathlib import Path

import pytest

from obu.profile import ProfileError, load_profile


def profile_error(path: Path) -> str:
    """The message of the :class:`ProfileError` that loading ``path`` raises (the test fails if it loads)."""
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    return str(info.value)

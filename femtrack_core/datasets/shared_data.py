"""Location of the third-party data sets (never copied into the repository).

The raw data live beside the checkout in ``../shared/data`` (see its README);
``FEMTRACK_SHARED_DATA`` overrides the location. Code that needs them calls
:func:`shared_data_dir`, and tests skip cleanly when it returns ``None``.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Repository root (the folder holding ``package.xml``) when run from a checkout.
REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_data_dir() -> Path | None:
    """The shared data folder, or ``None`` if it is not present."""
    override = os.environ.get("FEMTRACK_SHARED_DATA")
    candidate = Path(override) if override else REPO_ROOT.parent / "shared" / "data"
    return candidate if candidate.is_dir() else None


def lower_limb_dir() -> Path | None:
    """``llp26-lower-limb`` (23 subjects' femur, tibia+fibula, patella; MPL-2.0), or ``None``."""
    root = shared_data_dir()
    path = root / "llp26-lower-limb" if root else None
    return path if path and path.is_dir() else None


def jtml_dir() -> Path | None:
    """``jtml-biplane-tka`` (real biplane frames of a knee replacement; BSD-3), or ``None``."""
    root = shared_data_dir()
    path = root / "jtml-biplane-tka" if root else None
    return path if path and path.is_dir() else None

"""Paths and MJCF names, in one place; the paper's timing and cost numbers come from ``paper``."""

from __future__ import annotations

import os
from pathlib import Path

from mjbalance import paper

_PACKAGE_DIR = Path(__file__).resolve().parent


def _mjcf_dir() -> Path:
    """The MJCF folder: ``mjbalance/mjcf`` in an installed wheel, the top-level ``mjcf/`` in a source checkout."""
    packaged = _PACKAGE_DIR / "mjcf"
    return packaged if (packaged / "one_link.xml").is_file() else _PACKAGE_DIR.parent / "mjcf"


MJCF_DIR: Path = _mjcf_dir()
"""Folder of ``one_link.xml`` ... ``four_link.xml`` and ``common/``."""

MODEL_NAMES: tuple[str, ...] = ("one_link", "two_link", "three_link", "four_link")
"""The paper's four models, in the order of its sections 1-4."""

FOOT_VARIANTS: tuple[str, ...] = ("contact", "pinned")
"""``contact``: the foot stands on the floor (planar root joints); ``pinned``: the paper's welded ankle."""

# MJCF names shared by every model file.
FOOT_BODY = "foot"
SOLE_GEOM = "sole"
FLOOR_GEOM = "floor"
ROOT_JOINTS: tuple[str, str, str] = ("root_x", "root_z", "root_pitch")
FOOT_FLOOR_SENSOR = "foot_floor"
BODY_FLOOR_SENSOR = "body_floor"
STAND_KEY = "stand"
SIDE_CAMERA = "side"
TRACK_CAMERA = "track"

# The paper's timing and cost (eq. 3, 6, 9), used by the simulation.
CONTROL_PERIOD_S = paper.CONTROL_PERIOD_S
TORQUE_COST_WEIGHT = paper.TORQUE_COST_WEIGHT
IMPULSE_DURATION_S = paper.IMPULSE_DURATION_S
GRAVITY_M_S2 = 9.81
"""Only for closed forms in messages; the simulation uses the compiled model's own gravity."""

DATA_DIR_ENV = "MJBALANCE_DATA_DIR"
"""Environment variable naming another data folder (same layout) for every read and write of shipped data: how
``mjbalance tables build`` runs its stages against the folder it builds. Read once, when mjbalance is imported."""
DATA_DIR: Path = Path(os.environ[DATA_DIR_ENV]).resolve() if os.environ.get(DATA_DIR_ENV) else _PACKAGE_DIR / "data"
"""Shipped data (push tables, bounds, golden values): the package's ``data/`` unless ``MJBALANCE_DATA_DIR`` is set."""
TABLES_DIR: Path = DATA_DIR / "tables"
"""Shipped push tables, one JSON file per model: ``<model>.json``."""

REST_MARGIN_RAD = 0.04
"""How far inside every joint range (rad) the online controller's closed loop comes to rest
(``online.LIMIT_MARGIN_RAD``) and where the late entries' rest targets lie (``late.LateConfig.margin_rad``)."""

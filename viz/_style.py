"""Colours and labels shared by the Rerun recordings and the matplotlib figures (no rerun import here).

One fixed colour per policy class (``Policy.colour``), keyed on the policy name, so that a class looks the
same in every recording and figure of the project; names outside the registry get a stable colour from a
spare palette.
"""

from __future__ import annotations

import zlib

import numpy as np

from youla_mjx.policies import POLICIES

# Order, colour and label of each class come from the registry (``policies.POLICIES``).
POLICY_ORDER = tuple(POLICIES)
_POLICY_HEX = {n: cls.colour for n, cls in POLICIES.items()}
_SPARE_HEX = ("#8c564b", "#e377c2", "#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173")
LABELS = {n: cls.label for n, cls in POLICIES.items()}

STATE_NAMES = ("p", "p_dot", "theta", "theta_dot")
STATE_UNITS = ("m", "m/s", "rad", "rad/s")


def policy_hex(name: str) -> str:
    """The colour of a policy class as ``#rrggbb``."""
    if name in _POLICY_HEX:
        return _POLICY_HEX[name]
    return _SPARE_HEX[zlib.crc32(name.encode()) % len(_SPARE_HEX)]


def policy_rgb(name: str) -> np.ndarray:
    """The colour of a policy class as floats in [0, 1], shape ``(3,)``."""
    h = policy_hex(name).lstrip("#")
    return np.array([int(h[i:i + 2], 16) for i in (0, 2, 4)], dtype=float) / 255.0


def policy_rgba8(name: str, alpha: float = 1.0) -> list[int]:
    """The colour of a policy class as 8-bit RGBA (Rerun's colour format)."""
    return [int(round(c * 255)) for c in policy_rgb(name)] + [int(round(alpha * 255))]


def policy_label(name: str) -> str:
    return LABELS.get(name, name)


def ordered(names) -> list[str]:
    """Policy names in the table's order, unknown names last in their given order."""
    names = list(names)
    known = [n for n in POLICY_ORDER if n in names]
    return known + [n for n in names if n not in POLICY_ORDER]

"""Model mismatch: seeded plants around the nominal one, for the benchmark and the campaign.

Every listed parameter is drawn on its own axis of a Latin hypercube
(``scipy.stats.qmc.LatinHypercube``): over n draws each axis has exactly one draw in each
of n equal strata, so half of the draws lie below nominal and half above (both signs),
whatever the seed. Ranges (issue 11): +-10 % on the inertias, friction, K_t, K_s and
gravity; backlash x0.5 to x2 (log-uniform).
"""

from __future__ import annotations

import math
from typing import Any

from hil.params import PlantParams

SPREAD = 0.10  # +-10 %
BACKLASH = (0.5, 2.0)  # factor range, log-uniform
# parameter name -> (section, key) of the plant overrides; friction is under gearbox
PARAMS: dict[str, tuple[str, ...]] = {
    "j_m": ("motor", "j_m"), "j_l": ("link", "j_l"),
    "coulomb": ("gearbox", "friction", "coulomb"), "viscous": ("gearbox", "friction", "viscous"),
    "stiction": ("gearbox", "friction", "stiction"), "kt": ("motor", "kt"),
    "k_s": ("gearbox", "k_s"), "gravity": ("link", "gravity"),
    "backlash": ("gearbox", "backlash"),
}


def factors(n: int, seed: int) -> list[dict[str, float]]:
    """n seeded draws of the factor (plant / nominal) of every parameter in PARAMS."""
    if n < 0:
        raise ValueError("the number of draws must be >= 0")
    if n == 0:
        return []
    from scipy.stats import qmc  # a draw-time import: the CLI loads this module at start

    u = qmc.LatinHypercube(d=len(PARAMS), seed=seed).random(n)
    lo, hi = math.log(BACKLASH[0]), math.log(BACKLASH[1])
    out = []
    for row in u:
        f = {name: 1.0 + SPREAD * (2.0 * x - 1.0) for name, x in zip(PARAMS, row, strict=True)}
        f["backlash"] = math.exp(lo + (hi - lo) * row[list(PARAMS).index("backlash")])
        out.append(f)
    return out


def overrides(f: dict[str, float], base: PlantParams | None = None) -> dict[str, Any]:
    """The plant overrides (for ``tomlconf.replace``) of one draw of factors."""
    p = base or PlantParams()
    out: dict[str, Any] = {}
    for name, path in PARAMS.items():
        obj: Any = p
        for key in path:
            obj = getattr(obj, key)
        node = out
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = float(obj) * f[name]
    # j_l >= m c^2 and stiction >= coulomb hold over these ranges for the default plant
    return out


def draws(n: int, seed: int, base: PlantParams | None = None) -> list[dict[str, Any]]:
    """n seeded plant overrides around ``base`` (default plant), each with its own noise seed."""
    p = base or PlantParams()
    out = []
    for k, f in enumerate(factors(n, seed), start=1):
        o = overrides(f, p)
        o["simulation"] = {"seed": p.simulation.seed + k}
        out.append(o)
    return out

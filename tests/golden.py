"""The paper authors' open-loop Simulink run (``shared/data/authors_open_loop.csv``) and its replay.

The golden file is the authors' variable-step output; its inputs are piecewise constant on the 2-s
grid from t = −180 s. :func:`replay` integrates our model on that grid and evaluates the outputs at
every golden sample time by one extra RK4 step of partial length from the preceding sub-step state,
so the comparison involves no interpolation error.
"""
from __future__ import annotations

import functools

import numpy as np
import pandas as pd

from districtfr.core.paths import shared_data_dir
from districtfr.models.twosite.equations import outputs_function, rk4_step_function
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams

DT_S = 2.0
T0_S = -180.0


@functools.lru_cache(maxsize=None)
def golden() -> pd.DataFrame:
    return pd.read_csv(shared_data_dir() / "authors_open_loop.csv")


def golden_inputs() -> np.ndarray:
    """(1290, 2) inputs of the golden run, one row per 2-s step from t = −180 s."""
    g = golden()
    k = np.floor((g["t_s"].to_numpy() - T0_S) / DT_S + 1e-9).astype(int)
    n = int(round((g["t_s"].iloc[-1] - T0_S) / DT_S))
    u = np.full((n, 2), np.nan)
    for j, col in enumerate(("u1", "u2")):
        s = pd.Series(g[col].to_numpy()).groupby(k).first()
        s = s[s.index < n]
        u[s.index.to_numpy(), j] = s.to_numpy()
    assert np.all(np.isfinite(u)), "every 2-s step of the golden run has a sample"
    return u


def replay(params: TwoSiteParams | None = None, substep_s: float = 0.01):
    """Our outputs at the golden sample times: (t, y (n, 3) scaled) for the golden inputs."""
    P = params or TwoSiteParams()
    p = np.array(P.vector())
    g = golden()
    u = golden_inputs()
    n_sub = int(round(DT_S / substep_s))
    h = DT_S / n_sub
    step = rk4_step_function()
    acc = step.mapaccum("acc", n_sub)
    x = equilibrium(P=P)[0]
    grid = []  # states at every sub-step start, (n_steps*n_sub, 13)
    for k in range(len(u)):
        xs = np.asarray(acc(x, np.tile(u[k][:, None], (1, n_sub)), p, h))
        grid.append(np.column_stack([x[:, None], xs[:, :-1]]))
        x = xs[:, -1]
    grid = np.hstack(grid + [x[:, None]])  # (13, n_steps*n_sub + 1)
    t = g["t_s"].to_numpy()
    j = np.minimum(np.floor((t - T0_S) / h + 1e-9).astype(int), grid.shape[1] - 1)
    tau = t - (T0_S + j * h)
    ku = np.minimum(j // n_sub, len(u) - 1)
    xe = step.map(len(t))(grid[:, j], u[ku].T, p, tau)
    y = np.asarray(outputs_function().map(len(t))(xe, p)[0]).T
    return t, y

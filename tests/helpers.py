"""Small builders the tests share: the paper's reference, measurements and previews of the two-site
plant in the contract's generic form (outputs and references by name)."""
from __future__ import annotations

import functools

import numpy as np

from districtfr.core.contract import Measurement, Preview
from districtfr.cosim.market.base import RegulationReference
from districtfr.models.twosite import PLANT


def paper_reference(signal, *, nominal_mw: float = 5.0, amplitude_mw: float = 2.0, y2_ref_mjps: float | None = None,
                    start_offset_s: float = 0.0, params=None) -> RegulationReference:
    """y1_ref = nominal + amplitude·signal, y2_ref constant (default: the model's equilibrium heat
    flow at nominal power, 1.687 MJ/s for the default parameters)."""
    if y2_ref_mjps is None:
        y2_ref_mjps = PLANT.setpoint("y2_mjps", params if params is not None else PLANT.make_params(), nominal_mw)
    return RegulationReference(signal, "y1_mw", nominal_mw, amplitude_mw, {"y2_mjps": float(y2_ref_mjps)},
                               start_offset_s=start_offset_s)


def measurement(k: int, t_s: float, x, y1_mw: float, y2_mjps: float, pressure_kpa: float, signals=None) -> Measurement:
    """A measurement of the two-site plant's three interface outputs."""
    return Measurement(k=k, t_s=t_s, x=None if x is None else np.asarray(x, float),
                       outputs={"y1_mw": float(y1_mw), "y2_mjps": float(y2_mjps), "pressure_kpa": float(pressure_kpa)},
                       signals=dict(signals or {}))


def preview(t_s: float, dt_s: float, y1_mw, y2_mjps, signal=None) -> Preview:
    """A preview of the two-site plant's two references."""
    y1 = np.asarray(y1_mw, float)
    return Preview(t_s=t_s, dt_s=dt_s, signal=np.zeros(y1.size) if signal is None else np.asarray(signal, float),
                   references={"y1_mw": y1, "y2_mjps": np.asarray(y2_mjps, float)})


@functools.lru_cache(maxsize=2)
def twosite_spec(measured_only: bool = False):
    """The two-site plant's FMU spec (built once per test session)."""
    return PLANT.fmu_spec(measured_only=measured_only)


def twosite_layout() -> dict[str, int]:
    """Value references of the two-site FMU: STATE0, DER0, U0, Y0 (the physical outputs), YSCALED0
    (the scaled ones, after the three physical), P0, SUBSTEP."""
    from districtfr.fmus.build import layout_of
    L = dict(layout_of(twosite_spec()))
    L["YSCALED0"] = L["Y0"] + 3
    return L

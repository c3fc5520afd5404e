"""A second regulation market, as a test double: one module (this one) and one registry line
(``districtfr.cosim.market.base.MARKETS["toy_flat"] = "tests.toymarket:MARKET"``, made by the test).

Its rules, simple enough to check by hand: the signal is the ``dispatch`` column of a CSV
(``t_s,dispatch``); a run is scored per 15-minute interval by its tracking,
``1 − mean|response − signal| / 2`` (clipped to [0, 1]), the hour's score the mean of its
intervals; an hour pays ``capacity_mw · score · price`` [$] at one flat price per hour.
"""
from __future__ import annotations

import numpy as np

from districtfr.cosim.market.signal import load_signal

INTERVAL_S = 900.0


class FlatMarket:
    name = "toy_flat"
    key = "flat"
    signal_column = "dispatch"
    score_keys = ("tracking",)
    qualifying_score = 0.9

    def load_signal(self, path, *, column=None):
        return load_signal(path, column=column or self.signal_column)

    def score(self, signal, response, dt_s, *, t0_s=0.0):
        s, r = np.asarray(signal, float), np.asarray(response, float)
        per = int(round(INTERVAL_S / dt_s))
        n = s.size // per
        if n == 0:
            raise ValueError(f"need at least one complete {INTERVAL_S:g}-s interval")
        e = np.abs(r[:n * per] - s[:n * per]).reshape(n, per).mean(axis=1)
        tracking = np.clip(1.0 - e / 2.0, 0.0, 1.0)
        hour = (np.arange(n) * INTERVAL_S // 3600.0).astype(int)
        hours = np.unique(hour)
        return {"tracking": float(tracking.mean()), "n_windows": int(n),
                "hour_start_s": t0_s + hours * 3600.0,
                "hourly_composite": np.array([tracking[hour == h].mean() for h in hours])}

    def settle(self, capacity_mw, hourly_score, prices, *, hours=None, **assumptions):
        s = np.asarray(hourly_score, float)
        price = np.asarray(prices, float)[: s.size]
        return {"total_usd": float(np.sum(capacity_mw * s * price)), "unpriced_hours": int(s.size - price.size)}

    def load_prices(self, path):
        return np.loadtxt(path, delimiter=",", skiprows=1, usecols=1, ndmin=1)


MARKET = FlatMarket()

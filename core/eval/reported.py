"""Published rows of the paper's comparison table, for tables of the real datasets (never of the built-in data).

Every number below was read from `shared/paper/DynamicHOI.tex`, Table 1 ("Comparison on HOT3D, HO3D-v2, and
DexYCB datasets", label `tab:comparison`), subtables (a) HOT3D (`tab:hot3d`), (b) HO3D-v2 (`tab:ho3d`) and
(c) DexYCB (`tab:dexycb`). A "--" cell there is a missing key here. Keys are those of
`dhoi_bench.core.eval.evaluate` in its units (W/WA in cm, PA/MPJPE in mm, ACCEL in mm/frame^2, RTE and the object
columns in %, AUC / F in [0, 1]). The paper marks with a dagger the rows its authors reproduced; those method
names end in "*" here. Their measurement setup (real WiLoR / FoundationPose inputs, the full test sets) is not
this suite's, so these rows are orientation, not a result of this code.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

__all__ = ["ReportedRow", "REPORTED", "REPORTED_NOTE", "reported_rows"]

PAPER = "DynamicHOI"
REPORTED_NOTE = ("Rows marked [reported ...] are copied from the paper (DynamicHOI.tex, Table 1, label "
                 "tab:comparison), not measured by this suite; * = reproduced by the paper's authors (its dagger).")


@dataclass(frozen=True)
class ReportedRow:
    """One published row: method name, where it was read (paper and table), and {metric key: value}."""

    method: str
    table: str
    values: Mapping[str, float] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """The row's name in a table: "<method> [reported in <paper> <table>]"."""
        return f"{self.method} [reported in {PAPER} {self.table}]"


_HOT3D = "Table 1a (tab:hot3d)"
_HO3D = "Table 1b (tab:ho3d)"
_DEXYCB = "Table 1c (tab:dexycb)"


def _hot3d_hand(w, wa, pa, accel, rte):
    return {"w_mpjpe_cm": w, "wa_mpjpe_cm": wa, "pa_mpjpe_mm": pa, "accel_mm_f2": accel, "rte_pct": rte}


def _hot3d_obj(add1, add3, adds1, adds3, d01, accel, d5c5):
    vals = {"add_auc10": add1, "add_auc30": add3, "adds_auc10": adds1, "adds_auc30": adds3, "d01_pct": d01,
            "obj_accel_mm_f2": accel, "deg5cm5_pct": d5c5}
    return {k: v for k, v in vals.items() if v is not None}


def _ho3d(pa, auc, pa_v, auc_v, f5, f15, accel=None):
    vals = {"pa_mpjpe_mm": pa, "pa_auc": auc, "pa_v_mm": pa_v, "auc_v": auc_v, "f5": f5, "f15": f15,
            "accel_mm_f2": accel}
    return {k: v for k, v in vals.items() if v is not None}


def _dexycb(mpjpe, pa, auc, accel):
    vals = {"mpjpe_mm": mpjpe, "pa_mpjpe_mm": pa, "pa_auc": auc, "accel_mm_f2": accel}
    return {k: v for k, v in vals.items() if v is not None}


REPORTED: Mapping[str, tuple[ReportedRow, ...]] = MappingProxyType({
    "hot3d": (
        ReportedRow("WiLoR*", _HOT3D, _hot3d_hand(11.74, 3.70, 6.52, 16.22, 75.16)),
        ReportedRow("FoundationPose*", _HOT3D, _hot3d_obj(12.8, 38.9, 25.3, 52.8, 6.5, 70.15, 6.7)),
        ReportedRow("HaWoR*", _HOT3D, _hot3d_hand(11.73, 3.92, 8.38, 12.90, 73.69)),
        ReportedRow("WHOLE", _HOT3D, {"w_mpjpe_cm": 10.41, "wa_mpjpe_cm": 3.26, "pa_mpjpe_mm": 6.67,
                                      "add_auc30": 51.1, "adds_auc30": 69.9}),
        ReportedRow("DynamicHOI", _HOT3D, {**_hot3d_hand(5.26, 1.83, 4.15, 1.68, 73.49),
                                           **_hot3d_obj(25.8, 65.4, 48.2, 78.4, 7.1, 5.57, 9.8)}),
    ),
    "ho3d": (
        ReportedRow("WiLoR*", _HO3D, _ho3d(7.67, 0.847, 7.66, 0.846, 0.647, 0.984, 4.12)),
        ReportedRow("AMVUR", _HO3D, _ho3d(8.30, 0.835, 8.20, 0.836, 0.608, 0.965)),
        ReportedRow("HaMeR", _HO3D, _ho3d(7.70, 0.846, 7.90, 0.841, 0.635, 0.980)),
        ReportedRow("Hamba", _HO3D, _ho3d(7.50, 0.850, 7.70, 0.846, 0.648, 0.982)),
        ReportedRow("DynamicHOI", _HO3D, _ho3d(7.45, 0.851, 7.49, 0.850, 0.656, 0.985, 2.77)),
    ),
    "dexycb": (
        ReportedRow("WiLoR*", _DEXYCB, _dexycb(11.52, 5.33, 0.893, 6.88)),
        ReportedRow("Deformer", _DEXYCB, _dexycb(13.64, 5.22, None, 6.77)),
        ReportedRow("HaWoR*", _DEXYCB, _dexycb(11.09, 5.32, 0.894, 3.88)),
        ReportedRow("PAD-Hand", _DEXYCB, _dexycb(10.56, 4.63, None, 3.34)),
        ReportedRow("DynamicHOI", _DEXYCB, _dexycb(9.51, 4.68, 0.906, 3.27)),
    ),
})
"""{dataset: published rows}, only for the real datasets (dexycb, ho3d, hot3d)."""


def reported_rows(dataset: str) -> tuple[ReportedRow, ...]:
    """The published rows of a real dataset; () for any other name (the built-in data above all)."""
    return REPORTED.get(dataset, ())

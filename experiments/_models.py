"""The Table 1 models and the large LV used by the benchmarks and the Table 1 study."""

from __future__ import annotations

import heartfem as hf
from heartfem import shapes

#: name → (mesh factory, Table 1 parameters, the paper's Δt, set held fixed)
TABLE1 = {
    "column": (lambda: shapes.column(1), hf.Params(250.0, 100.0, 0.0, 0.1), 1e-3, "bottom"),
    "ellipsoids": (lambda: shapes.ellipsoid_shell(0), hf.Params(5.0, 2.0, 9e-5, 9e-5), 9e-3, None),
    "heart": (lambda: shapes.lv_ellipsoid(), hf.Params(0.04, 1.6e-3, 1e-4, 1e-4), 7.5e-3, "BASE"),
}
LV35K = (lambda: shapes.lv_ellipsoid(**shapes.LV_35K), hf.Params(0.04, 1.6e-3, 1e-4, 1e-4), 7.5e-3, "BASE")


def model_spec(name: str):
    if name == "lv35k":
        return LV35K
    return TABLE1[name]

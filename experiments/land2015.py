"""Land et al. 2015 cardiac-mechanics benchmark, problems 1–3, against the published consensus (issue 17, item 6).

    python -m experiments.land2015 [CONFIG.toml] [--quick] --out FILE.json

Land S, Gurev V, Arens S, … Niederer SA (2015) Verification of cardiac mechanics software:
benchmark problems and solutions for testing active and passive material behaviour. Proc. R.
Soc. A 471: 20150641, doi:10.1098/rspa.2015.0641 (eleven codes; "typical differences in
higher-resolution solutions at approximately 0.5 %").  Units: mm and kPa throughout.

* **Problem 1** (the bending beam): the box [0, 10] × [0, 1] × [0, 1] mm, clamped at x = 0, a
  follower pressure of 0.004 kPa on the bottom face z = 0; transversely isotropic Guccione
  C = 2 kPa, b_f = 8, b_t = 2, b_fs = 4 with the fibres along x.  Reported: the final z of the
  point (10, 0.5, 1).
* **Problem 2** (the inflated LV): the truncated ellipsoid of MODEL.md §8
  (:func:`heartfem.shapes.lv_ellipsoid`), base z = 5 held in all directions, a pressure of 10 kPa
  on the endocardium; isotropic Guccione C = 10 kPa, b_f = b_t = b_fs = 1.  Reported: the final z
  of the endocardial apex (0, 0, −17) and of the epicardial apex (0, 0, −20).
* **Problem 3** (the inflated and contracting LV): the same geometry and base, 15 kPa on the
  endocardium and an active tension T_a = 60 kPa (second Piola stress T_a f₀ ⊗ f₀), Guccione
  C = 2 kPa, b_f = 8, b_t = 2, b_fs = 4, with the benchmark's own fibre field
  (:func:`benchmark_fibres`: the helix angle α = 90° − 180° t of the ellipsoid parameter t, along the
  ellipsoid's own tangents).  :func:`heartfem.fibres.lv_fibres` has the same sign convention
  (+α turns the fibre from circumferential, counter-clockwise about +z, towards the base) but
  measures t by distances to the surfaces and takes its basis from the nearest-point direction, so
  the two fields differ inside the wall; this script uses the benchmark's.

The benchmark's material is incompressible.  heartfem's :class:`~heartfem.laws.Guccione` is the
isochoric/volumetric split with the bulk penalty U(J) = κ/4 (J² − 1 − 2 ln J); every run states its
κ (``kappa_over_C``) and the ``kappa_sweep`` section measures how the answer moves with κ/C on one
mesh — on linear tets a large κ locks (the answer stiffens with κ at a fixed mesh), a small one is
a different, compressible material.

**Consensus values** (CONSENSUS below; docs/land2015.md gives the sources and the search).  The
paper gives its results as figures and as solution files on its online tools, not as a table of
digits.  Problem 1: the 23 tip positions of the paper's results figure (all codes, all
resolutions), as a published benchmark collection keeps them — median 4.1681 mm, range 4.0247 to
4.1889 (the low ones coarse); 4.17 mm is used, and Thunderbolt.jl's Land 2015 test asserts the
same (u_z = 3.17 ± 0.02).  Problems 2–3: the Simula-FEniCS submission to the benchmark (Taylor–Hood,
incompressible, axisymmetric, converged to every printed digit), as filed in the benchmark's own
repository with the other codes' results, which agree on problem 2 within 0.2 % (endo −26.612,
epi −28.279 mm; problem 3: −12.347, −15.452 mm, where the codes of the earlier round spread 2–3 %).

Every discretization (problem, order, mesh, κ) is one row of ``runs``: mesh size h [mm], tets,
degrees of freedom, κ, the reported values, Newton iterations and wall time.  For each problem and
order the Richardson limit (:func:`experiments.multiresolution.richardson`) over the three finest
nested meshes is given beside the consensus.  Keys ``p1_deflection_z``, ``p2_endo_apex_z``,
``p2_epi_apex_z``, ``p3_endo_apex_z``, ``p3_epi_apex_z`` hold the finest discretization's values.

Discretizations: ``orders`` (1: linear tets, 2: 10-node tets from the shapes' ``order=2``) times
``formulations`` (``"standard"``; ``"anp"``, the locking-free average-nodal-pressure linear tet of
:mod:`heartfem.anp`), each with its own mesh series (``[series.p2]`` …).  The Richardson limit
(:func:`richardson_h`) allows any mesh ratios (the P2 beam runs n = 1, 2, 3, 4).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from pydantic import Field

import heartfem as hf
from heartfem.discretize import quadrature_points
from heartfem import laws
from heartfem.app.defaults import source_root
from heartfem.app.runner import ExperimentConfig
from heartfem.app.schema import Strict
from heartfem.stepping.static import equilibrium_equations

from ._cli import Outputs, parser, read_study, run_options

ROOT = source_root()

#: The benchmark's published consensus [mm] (module docstring; docs/land2015.md for the sources).
CONSENSUS = {
    "p1_deflection_z": {
        "value": 4.17, "median": 4.1681, "min": 4.0247, "max": 4.1889, "n_solutions": 23,
        "source": "Land et al. 2015, problem 1 results figure (deflection of (10, 0.5, 1) by code and resolution): "
                  "the 23 plotted tip positions, as kept in the solids4foam solid-benchmarks reference data "
                  "(referenceData/land1Data.csv, land_problem1_reference_stats.gp: minimum 4.0247, median 4.1681, "
                  "maximum 4.1889 mm; the low values are coarse solutions); Thunderbolt.jl's own Land 2015 test "
                  "(test/validation/land2015.jl) asserts u_z = 3.17 ± 0.02 mm, z = 4.17"},
    # Problems 2–3: the Simula-FEniCS submission to the benchmark (Pezzuto; Taylor–Hood P2/P1, fully
    # incompressible, axisymmetric, converged to the digits shown from ndiv = 8 to 64), as filed in
    # the benchmark's own repository (OpenHeartDevelopers/vgurev-mechbench, "problem 2/Simula-FEniCS/
    # info.txt", "problem 3/Simula-FEniCS/info.txt"; the same tables in finsberg/mechbench,
    # summary_results.txt).  Other codes of the benchmark's earlier round ("old_results/problem 2/
    # Summary" there) agree on problem 2 within 0.2 %: Cardioid −26.608 / −28.2766, Johns Hopkins
    # −26.6186 / −28.3311, the isochoric Q2 runs −26.60 / −28.28 (endo / epi).
    "p2_endo_apex_z": {
        "value": -26.612, "others": {"Cardioid": -26.608, "JohnsHopkins": -26.6186, "Sander_N8_isochoric": -26.6023},
        "source": "Land et al. 2015 problem 2, Simula-FEniCS submission (Taylor–Hood P2/P1, incompressible, "
                  "axisymmetric, ndiv 16–64): OpenHeartDevelopers/vgurev-mechbench, 'problem 2/Simula-FEniCS/info.txt' "
                  "(= finsberg/mechbench summary_results.txt); other codes in 'old_results/problem 2/Summary'"},
    "p2_epi_apex_z": {
        "value": -28.279, "others": {"Cardioid": -28.2766, "JohnsHopkins": -28.3311, "Sander_N8_isochoric": -28.2805},
        "source": "as p2_endo_apex_z"},
    "p3_endo_apex_z": {
        "value": -12.347,
        "source": "Land et al. 2015 problem 3, Simula-FEniCS submission (Taylor–Hood P2/P1, incompressible, "
                  "axisymmetric, ndiv 32–64): OpenHeartDevelopers/vgurev-mechbench, 'problem 3/Simula-FEniCS/info.txt'. "
                  "The earlier round ('old_results/problem 3/Summary') spread more: Cardioid −12.6466, Johns Hopkins "
                  "−12.2896 (2–3 % of the apex displacement)"},
    "p3_epi_apex_z": {"value": -15.452, "source": "as p3_endo_apex_z (Cardioid −15.5465, Johns Hopkins −15.2207 in the "
                                                  "earlier round)"},
}

#: Guccione constants of each problem [kPa, -]; pressures [kPa]; active tension [kPa].
MATERIAL = {1: dict(C=2.0, bf=8.0, bt=2.0, bfs=4.0), 2: dict(C=10.0, bf=1.0, bt=1.0, bfs=1.0),
            3: dict(C=2.0, bf=8.0, bt=2.0, bfs=4.0)}
PRESSURE = {1: 0.004, 2: 10.0, 3: 15.0}
TENSION = 60.0
BEAM_POINT = (10.0, 0.5, 1.0)
KEYS = {1: ("p1_deflection_z",), 2: ("p2_endo_apex_z", "p2_epi_apex_z"), 3: ("p3_endo_apex_z", "p3_epi_apex_z")}


class Sweep(Strict):
    """κ/C values run on one mesh of one problem (``mesh``: an entry of that discretization's
    list) with one discretization (``order``, ``formulation``)."""

    problem: int = Field(1, ge=1, le=3)
    mesh: int = Field(0, ge=0)
    order: int = Field(1, ge=1, le=2)
    formulation: str = "standard"
    kappa_over_C: list[float] = Field(default_factory=lambda: [10.0, 100.0, 1000.0])


class Series(Strict):
    """One discretization's own mesh series and settings (``[series.p2]``, ``[series.p1_anp]``),
    over the top-level keys of the same names; ``None``: the top-level value (``problems``: those
    of the top level this discretization runs)."""

    problems: list[int] | None = None
    beam_n: list[int] | None = None
    lv_levels: list[int] | None = None
    lv_n_trans: int | None = Field(None, ge=1)
    kappa_over_C: dict[str, float] | None = None
    load_steps: dict[str, int] | None = None


class Config(ExperimentConfig):
    """``problems``: which of 1, 2, 3; ``orders``: element orders (1: linear tets, 2: quadratic);
    ``formulations``: ``"standard"`` and/or ``"anp"`` (the locking-free average-nodal-pressure
    linear tet, :mod:`heartfem.anp`; linear tets only — with order 2 it is reported as skipped);
    each (order, formulation) is one discretization named ``p1``, ``p2``, ``p1_anp``;
    ``beam_n``: problem 1 meshes, cells per mm (the point (10, 0.5, 1) is a node for even n, a
    mid-edge point for odd n); ``lv_levels``: problems 2–3 meshes, ``lv_ellipsoid(n_trans, level)``
    levels (nested); ``lv_n_trans``: transmural cells at level 0; ``kappa_over_C``: κ/C of each
    problem's mesh series (``{"1": 1000, ...}``); ``load_steps``: initial load increments per
    problem (``{"1": 4, ...}``); ``series``: per-discretization overrides of ``problems`` and those five keys
    (:class:`Series`); ``report``: the discretization whose finest converged mesh fills the
    top-level keys (default: the first of p2, p1_anp, p1 that ran; a key it did not run comes from
    the next of those, named in ``reported_by``); ``kappa_sweep``; ``quick``:
    the keys ``--quick`` puts over these (read by the command line only); ``out``: the JSON file
    (its folder also receives the run record)."""

    problems: list[int] = Field(default_factory=lambda: [1, 2, 3], min_length=1)
    orders: list[int] = Field(default_factory=lambda: [1], min_length=1)
    formulations: list[str] = Field(default_factory=lambda: ["standard"], min_length=1)
    beam_n: list[int] = Field(default_factory=lambda: [2, 4, 8], min_length=1)
    lv_levels: list[int] = Field(default_factory=lambda: [0, 1, 2], min_length=1)
    lv_n_trans: int = Field(1, ge=1)
    kappa_over_C: dict[str, float] = Field(default_factory=lambda: {"1": 1000.0, "2": 100.0, "3": 100.0})
    load_steps: dict[str, int] = Field(default_factory=lambda: {"1": 4, "2": 5, "3": 10})
    series: dict[str, Series] = Field(default_factory=dict)
    report: str | None = None
    kappa_sweep: list[Sweep] = Field(default_factory=list)
    quick: dict = Field(default_factory=dict)
    out: str | None = None

    def setting(self, name: str, disc: str):
        """The value of ``name`` for discretization ``disc``: its series' override, else the top level."""
        own = self.series.get(disc)
        value = getattr(own, name) if own is not None else None
        return getattr(self, name) if value is None else value


def disc_name(order: int, formulation: str = "standard") -> str:
    """``p1``, ``p2``, ``p1_anp``: the discretization's name in the config and the results."""
    return f"p{order}" + ("" if formulation == "standard" else f"_{formulation}")


# ------------------------------------------------------------------------------------------ meshes
def _shape(fn, order: int, *args, **kw):
    """``fn(*args, **kw)`` for linear tets; with ``order=2`` the shape's quadratic variant."""
    if order == 1:
        return fn(*args, **kw)
    try:
        return fn(*args, order=order, **kw)
    except TypeError as exc:
        raise NotImplementedError(f"heartfem.shapes.{fn.__name__} makes no order-{order} mesh yet ({exc})") from None


def beam_mesh(n: int, order: int = 1):
    """Problem 1's box, ``n`` cells per mm (Kuhn-split cubes: 60 n³ tets); its clamp (x = 0)
    nodes.  :func:`heartfem.shapes.column` names z = 0 "bottom" — the benchmark's pressure face.
    (Cells twice as long along the beam are no bargain: P2 at n = 2 gives z = 3.81 mm on them
    against 4.04 on cubes, measured.)"""
    mesh = _shape(hf.shapes.column, order, n, size=(10.0, 1.0, 1.0))
    clamp = np.flatnonzero(np.abs(mesh.points[:, 0]) < 1e-9)
    return mesh, clamp


def lv_mesh(level: int, n_trans: int = 1, order: int = 1):
    """Problems 2–3's ellipsoid: (13, 9, n_trans) cells times 2**level."""
    return _shape(hf.shapes.lv_ellipsoid, order, n_trans=n_trans, level=level)


def probe(mesh, x, point) -> np.ndarray:
    """Deformed position [mm] of the material point at rest position ``point``: the positions ``x
    (N, 3)`` interpolated with the element's own shape functions in the first tet that contains it
    (barycentric λ from its four vertices; linear tets: λ; quadratic tets: λ_i(2λ_i − 1) at the
    vertices and 4 λ_i λ_j at the mid-edge nodes, meshio order 01, 12, 02, 03, 13, 23).  The probed
    points of the benchmark are nodes, edge points or face points of straight-sided tets, where the
    vertex λ are exact."""
    P = np.asarray(mesh.points, np.float64)
    T = np.asarray(mesh.tets)
    V = T[:, :4]
    q = np.asarray(point, np.float64)
    A = np.transpose(P[V[:, 1:]] - P[V[:, :1]], (0, 2, 1))  # (E, 3, 3): columns x_k − x_0
    lam = np.linalg.solve(A, (q - P[V[:, 0]])[..., None])[..., 0]
    bary = np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)
    inside = np.flatnonzero((bary >= -1e-9).all(axis=1))
    if inside.size == 0:
        raise ValueError(f"the point {tuple(point)} lies in no tet of the mesh")
    e = inside[0]
    b = bary[e]
    if T.shape[1] == 4:
        w = b
    else:
        edges = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))
        w = np.concatenate([b * (2.0 * b - 1.0), [4.0 * b[i] * b[j] for i, j in edges]])
    return w @ np.asarray(x, np.float64)[T[e]]


def mesh_size(mesh) -> float:
    """Mean edge length [mm]."""
    e = np.asarray(mesh.edges()) if hasattr(mesh, "edges") else None
    if e is None:
        t = np.asarray(mesh.tets)
        e = np.concatenate([t[:, [a, b]] for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))])
    return float(np.linalg.norm(mesh.points[e[:, 0]] - mesh.points[e[:, 1]], axis=1).mean())


# ------------------------------------------------------------------------------------------ fibres
def benchmark_fibres(points, *, alpha_endo: float = 90.0, alpha_epi: float = -90.0) -> np.ndarray:
    """The benchmark's fibre frames ``(Q, 3, 3)`` (rows f₀, s₀, n₀) at ``points (Q, 3)`` [mm].

    Land et al. 2015, problem 3: the wall is ``x = r_s(t) sin u cos v, y = r_s(t) sin u sin v,
    z = r_l(t) cos u`` with r_s = 7 + 3t, r_l = 17 + 3t, t ∈ [0, 1] (endo → epi), u ∈ [−π,
    −arccos(5/r_l)], v ∈ [−π, π]; the fibre is ``f₀ = sin α x_u/|x_u| + cos α x_v/|x_v|`` with
    α = 90° − 180° t (``alpha_endo + t (alpha_epi − alpha_endo)``).  Here t comes from the point by
    solving ``(x² + y²)/r_s(t)² + z²/r_l(t)² = 1`` (bisection; monotone in t), u and v from the
    point at that t.  x_u points from the apex to the base and x_v counter-clockwise about +z.  The
    sheet s₀ is the wall normal's part orthogonal to f₀ (Guccione with b_t on both cross-fibre
    directions does not see it); n₀ = f₀ × s₀.  On the axis (the apex) x_v vanishes: a fixed
    horizontal direction stands in."""
    p = np.asarray(points, np.float64)
    rho2, z = p[:, 0] ** 2 + p[:, 1] ** 2, p[:, 2]
    g = lambda t: rho2 / (7.0 + 3.0 * t) ** 2 + z**2 / (17.0 + 3.0 * t) ** 2 - 1.0  # noqa: E731  decreasing in t
    lo, hi = np.full(len(p), -0.5), np.full(len(p), 1.5)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        inside = g(mid) > 0.0  # the point lies outside the ellipsoid of parameter mid: t is larger
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    t = np.clip(0.5 * (lo + hi), 0.0, 1.0)
    rs, rl = 7.0 + 3.0 * t, 17.0 + 3.0 * t
    u = -np.arccos(np.clip(z / rl, -1.0, 1.0))  # u ∈ [−π, 0]: sin u ≤ 0
    v = np.arctan2(-p[:, 1], -p[:, 0])  # x = r_s sin u cos v with sin u < 0
    su, cu, sv, cv = np.sin(u), np.cos(u), np.sin(v), np.cos(v)
    xu = np.stack([rs * cu * cv, rs * cu * sv, -rl * su], axis=1)
    xv = np.stack([-rs * su * sv, rs * su * cv, np.zeros_like(su)], axis=1)
    nv = np.linalg.norm(xv, axis=1, keepdims=True)
    axis_pt = nv[:, 0] < 1e-9 * rs
    xv = np.where(axis_pt[:, None], np.array([[0.0, 1.0, 0.0]]), xv / np.where(nv > 0, nv, 1.0))
    xu = xu / np.linalg.norm(xu, axis=1, keepdims=True)
    a = np.deg2rad(alpha_endo + t * (alpha_epi - alpha_endo))[:, None]
    f = np.sin(a) * xu + np.cos(a) * xv
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    normal = np.cross(xv, xu)  # outward wall normal (x_v × x_u with x_v counter-clockwise, x_u up)
    s = normal - np.sum(normal * f, axis=1, keepdims=True) * f
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    return np.stack([f, s, np.cross(f, s)], axis=1)


def _constant_frames(mesh, f=(1.0, 0.0, 0.0), s=(0.0, 1.0, 0.0)) -> np.ndarray:
    """One frame per quadrature point (per tet for linear tets, four per quadratic tet)."""
    fr = np.array([f, s, np.cross(f, s)], np.float64)
    return np.broadcast_to(fr, (len(quadrature_points(mesh)), 3, 3)).copy()


def _centroids(mesh) -> np.ndarray:
    """Where the fibres are evaluated: the quadrature points (the tet centroids for linear tets)."""
    return quadrature_points(mesh)


# ------------------------------------------------------------------------------------------ solves
def _params(problem: int, kappa_over_C: float) -> laws.GuccioneParams:
    m = MATERIAL[problem]
    return laws.GuccioneParams(kappa=kappa_over_C * m["C"], **m)


def solve_problem(problem: int, mesh, *, kappa_over_C: float, load_steps: int, clamp=None,
                  formulation: str = "standard") -> dict:
    """One discretization of ``problem`` on ``mesh`` (``formulation``: of :class:`heartfem.Scene`):
    the reported z positions [mm], Newton iterations and wall time (compilation included)."""
    t0 = time.perf_counter()
    if problem == 1:
        effects = (hf.FixedNodes(clamp), hf.Pressure("bottom", values=(PRESSURE[1],)))
        frames = _constant_frames(mesh)
        probes = {"p1_deflection_z": BEAM_POINT}
    else:
        frames = _constant_frames(mesh) if problem == 2 else benchmark_fibres(_centroids(mesh))
        effects = [hf.FixedNodes("BASE"), hf.Pressure("ENDO", values=(PRESSURE[problem],))]
        if problem == 3:
            effects.append(hf.effects.ActiveStress(values=(TENSION,), fibres=frames))
        effects = tuple(effects)
        k = f"p{problem}"
        probes = {f"{k}_endo_apex_z": (0.0, 0.0, -17.0), f"{k}_epi_apex_z": (0.0, 0.0, -20.0)}
    scene = hf.Scene(mesh, effects, law="guccione", fibres=frames, dtype="float64", damping=False,
                     formulation=formulation)
    model = scene.compile(hf.BDF2(inertia=False))
    try:
        x, iterations = newton(model, _params(problem, kappa_over_C), load_steps)
    except RuntimeError as exc:  # recorded, not raised: one failed discretization keeps the study's others
        return {**{k: None for k in probes}, "newton_iterations": None, "wall_s": time.perf_counter() - t0,
                "failed": str(exc)}
    row = {k: float(probe(mesh, x, p)[2]) for k, p in probes.items()}
    row.update(newton_iterations=iterations, wall_s=time.perf_counter() - t0)
    return row


def newton(model, params, load_steps: int, *, tol: float = 1e-8, max_iter: int = 25, min_increment: float = 1e-4,
           predictor: bool = True):
    """Equilibrium positions ``(N, 3)`` [mm] under the full load and the Newton iterations it took.

    The load factor goes 0 → 1 in increments that start at ``1/load_steps`` and adapt: an increment
    whose Newton iteration diverges (``|r|`` non-finite — an inverted tet, ln J — or 10⁴ × its
    start) or does not converge in ``max_iter`` iterations is retried at half the size from the
    last equilibrium; one that converges in ≤ 6 iterations lets the next grow by 1.5 (at most the
    initial size).  Plain Newton steps on :func:`heartfem.stepping.static.equilibrium_equations`
    (the sparse jacfwd tangent); converged when ``|r| ≤ tol`` × the full load's rest residual or
    when ``|r|`` stops falling at round-off (below 10⁻⁶ of it).

    Not :func:`~heartfem.stepping.static.solve_static`: its backtracking on ``|r|`` refuses the
    first full step of an increment of these exponential laws (``|r|`` grows ×100 before the
    quadratic phase) and crawls (≈ 36 iterations an increment on problem 1, against 6 here); and
    its increments are fixed, where the LV's first increments need to be small."""
    import jax.numpy as jnp
    import scipy.sparse.linalg as spla

    from heartfem.stepping.static import BandedSolver

    residual, tangent, free = equilibrium_equations(model, params)
    _solve = BandedSolver()  # SuperLU on the tangent's band ordering (found once: its pattern is fixed)

    n = model.disc.n_nodes
    t = jnp.asarray(0.0, model.dtype)
    X = jnp.asarray(model.X, model.dtype)
    r_of = lambda y, s: np.asarray(residual(y, s, t), np.float64).reshape(-1)[free]  # noqa: E731
    scale = float(np.linalg.norm(r_of(X, 1.0))) or 1.0

    def increment(x, s):
        r = r_of(x, s)
        start, best = float(np.linalg.norm(r)), np.inf
        for it in range(max_iter + 1):
            rn = float(np.linalg.norm(r))
            if not np.isfinite(rn) or rn > 1e4 * max(start, tol * scale):
                return None, it
            if rn <= tol * scale or (rn <= 1e-6 * scale and rn >= 0.5 * best):
                return x, it  # converged, or stalled at round-off well below the load
            best = min(best, rn)
            dx = _solve(tangent(x, s, t), -r)
            if not np.all(np.isfinite(dx)):
                return None, it
            full = np.zeros(3 * n)
            full[free] = dx
            x = x + jnp.asarray(full.reshape(n, 3), model.dtype)
            r = r_of(x, s)
        return None, max_iter

    x, s, ds0 = X, 0.0, 1.0 / load_steps
    ds, total = ds0, 0
    prev = None  # the equilibrium before the last one and its load factor: the secant predictor's
    import warnings

    while s < 1.0 - 1e-12:
        ds = min(ds, 1.0 - s)
        y = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", spla.MatrixRankWarning)
            if predictor and prev is not None:  # start from the path extrapolated linearly in the load
                guess = x + (x - prev[0]) * (ds / (s - prev[1]))
                y, its = increment(guess, s + ds)
                total += its
            if y is None:
                y, its = increment(x, s + ds)
                total += its
        if y is None:
            ds *= 0.5
            if ds < min_increment:
                raise RuntimeError(f"Newton failed at load factor {s:.4g}: the increment fell below {min_increment:g}")
            continue
        prev, x, s = (x, s), y, s + ds
        if its <= 6:
            ds = min(1.5 * ds, ds0)
    return np.asarray(x), total


def _meshes(cfg: Config, problem: int, order: int, disc: str):
    """``[(label, mesh, clamp)]`` of one problem's series for discretization ``disc``, coarse to fine."""
    if problem == 1:
        return [(f"n={n}", *beam_mesh(n, order)) for n in cfg.setting("beam_n", disc)]
    n_trans = cfg.setting("lv_n_trans", disc)
    return [(f"level={lv}", lv_mesh(lv, n_trans, order), None) for lv in cfg.setting("lv_levels", disc)]


def _spacing(problem: int, label: str) -> float:
    """The series' nominal mesh size [mm]: 1/n for the beam, 2^−level × level 0's for the LV."""
    n = float(label.split("=")[1])
    return 1.0 / n if problem == 1 else 2.0 ** (-n)


def _row(problem, order, formulation, label, mesh, kappa_over_C, values) -> dict:
    return {"problem": problem, "order": order, "formulation": formulation, "discretization": disc_name(order, formulation),
            "mesh": label, "h_mm": mesh_size(mesh), "tets": int(mesh.n_tets), "nodes": int(mesh.n_nodes),
            "dofs": int(3 * mesh.n_nodes), "kappa_over_C": kappa_over_C,
            "kappa_kPa": kappa_over_C * MATERIAL[problem]["C"], **values,
            **{f"{k}_error_pct": error_pct(k, values.get(k)) for k in KEYS[problem]}}


def richardson_h(h, values) -> tuple[float, float]:
    """Limit and observed order of three solutions ``values`` on meshes of sizes ``h`` (coarse to
    fine, any ratios): p solves (f₂ − f₁)/(f₃ − f₂) = (h₁ᵖ − h₂ᵖ)/(h₂ᵖ − h₃ᵖ) (bisection over
    p ∈ [0.05, 12]), u∞ = f₃ + (f₃ − f₂) h₃ᵖ/(h₂ᵖ − h₃ᵖ).  With h halving each level this is
    :func:`experiments.multiresolution.richardson`.  Raises ``ValueError`` when the differences
    do not shrink monotonically (change sign, or no p in the bracket)."""
    h1, h2, h3 = (float(v) for v in h)
    f1, f2, f3 = (float(v) for v in values)
    d1, d2 = f2 - f1, f3 - f2
    if d1 == 0.0 or d2 == 0.0 or d1 * d2 < 0.0:
        raise ValueError(f"differences between levels {d1:.3g}, {d2:.3g}: not a monotone sequence to extrapolate")
    target = d1 / d2
    g = lambda p: (h1**p - h2**p) / (h2**p - h3**p) - target  # noqa: E731  increasing in p
    lo, hi = 0.05, 12.0
    if g(lo) > 0.0 or g(hi) < 0.0:
        raise ValueError(f"differences between levels do not shrink like h^p (ratio {1 / target:.3g}): nothing to extrapolate")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(mid) < 0.0 else (lo, mid)
    p = 0.5 * (lo + hi)
    return f3 + d2 * h3**p / (h2**p - h3**p), p


def _limits(rows) -> dict:
    """Richardson limit and observed order of each reported value over the three finest meshes."""
    out = {}
    rows = [r for r in rows if "failed" not in r]
    if len(rows) < 3:
        return out
    for key in KEYS[rows[0]["problem"]]:
        last = rows[-3:]
        meshes = [r["mesh"] for r in last]
        try:
            lim, p = richardson_h([_spacing(r["problem"], r["mesh"]) for r in last], [r[key] for r in last])
            out[key] = {"limit": float(lim), "order": float(p), "meshes": meshes}
        except ValueError as exc:
            out[key] = {"limit": None, "order": None, "why": str(exc), "meshes": meshes}
    return out


def _discretizations(cfg: Config):
    """``[(order, formulation)]`` in config order, and the skipped pairs with the reason."""
    out, skipped = [], []
    for order in cfg.orders:
        for form in cfg.formulations:
            if form != "standard" and order != 1:
                skipped.append((order, form, f"formulation {form!r} is a linear-tet formulation (heartfem.anp)"))
            else:
                out.append((order, form))
    return out, skipped


def run(cfg: Config, ctx) -> dict:
    outputs = Outputs(ctx, str(Path(cfg.out).parent) if cfg.out else None)
    runs, limits, skipped = [], {}, []
    discs, why = _discretizations(cfg)
    for order, form, reason in why:
        skipped.append({"order": order, "formulation": form, "why": reason})
    for problem in cfg.problems:
        for order, form in discs:
            name = disc_name(order, form)
            if problem not in cfg.setting("problems", name):
                continue
            try:
                series = _meshes(cfg, problem, order, name)
            except NotImplementedError as exc:
                skipped.append({"problem": problem, "order": order, "formulation": form, "why": str(exc)})
                ctx.log(f"problem {problem} {name}: skipped ({exc})")
                continue
            ratio = cfg.setting("kappa_over_C", name).get(str(problem), 1000.0)
            steps = cfg.setting("load_steps", name).get(str(problem), 5)
            rows = []
            for label, mesh, clamp in series:
                vals = solve_problem(problem, mesh, kappa_over_C=ratio, load_steps=steps, clamp=clamp, formulation=form)
                rows.append(_row(problem, order, form, label, mesh, ratio, vals))
                ctx.log(_describe(rows[-1]))
            runs += rows
            limits[f"p{problem}_{name}"] = _limits(rows)
    sweeps = []
    for sw in cfg.kappa_sweep:
        name = disc_name(sw.order, sw.formulation)
        label, mesh, clamp = _meshes(cfg, sw.problem, sw.order, name)[sw.mesh]
        steps = cfg.setting("load_steps", name).get(str(sw.problem), 5)
        for ratio in sw.kappa_over_C:
            vals = solve_problem(sw.problem, mesh, kappa_over_C=ratio, load_steps=steps, clamp=clamp,
                                 formulation=sw.formulation)
            sweeps.append(_row(sw.problem, sw.order, sw.formulation, label, mesh, ratio, vals))
            ctx.log("κ sweep: " + _describe(sweeps[-1]))
    ran = [disc_name(o, f) for o, f in discs]
    report = cfg.report or next((d for d in ("p2", "p1_anp", "p1") if d in ran), ran[0])
    preference = [report] + [d for d in ("p2", "p1_anp", "p1") if d != report] + ran
    result = {k: None for p in (1, 2, 3) for k in KEYS[p]}
    reported_by = {}
    for k in result:  # the finest converged mesh of the reported discretization, else of the next that ran k
        for d in preference:
            vals = [r[k] for r in runs if r["discretization"] == d and k in r and r[k] is not None]
            if vals:
                result[k], reported_by[k] = vals[-1], d
                break
    result.update(reported_discretization=report, reported_by=reported_by, runs=runs, richardson=limits, kappa_sweep=sweeps, skipped=skipped,
                  consensus={k: v for k, v in CONSENSUS.items()},
                  errors_vs_consensus=_errors(result, limits), units="mm, kPa")
    text = json.dumps(result, indent=1)
    if cfg.out:
        outputs(Path(cfg.out).name).write_text(text)
    else:
        outputs("land2015.json").write_text(text)
    return {k: result[k] for p in (1, 2, 3) for k in KEYS[p]}


REST_Z = {"p1_deflection_z": 1.0, "p2_endo_apex_z": -17.0, "p2_epi_apex_z": -20.0,
          "p3_endo_apex_z": -17.0, "p3_epi_apex_z": -20.0}


def error_pct(key: str, z) -> float | None:
    """Error [%] of the reported z against the consensus, relative to the consensus displacement
    (z − z_rest: the beam's deflection, the apex's descent); positive when the body moves more than
    the consensus."""
    ref = CONSENSUS[key]["value"]
    if ref is None or z is None:
        return None
    return 100.0 * (z - ref) / (ref - REST_Z[key])  # > 0: more displacement than the consensus


def _errors(result, limits) -> dict:
    """Relative errors [%] of the finest values and of the Richardson limits against the consensus;
    for problem 1 of the deflection (z − 1), for the LV of the apex displacement (z − z_rest)
    (:func:`error_pct`)."""
    out = {}
    for k, ref in CONSENSUS.items():
        if ref["value"] is None:
            continue
        e = {}
        if result.get(k) is not None:
            e["finest_pct"] = error_pct(k, result[k])
        for name, lim in limits.items():
            if k in lim and lim[k].get("limit") is not None:
                e[f"{name}_limit_pct"] = error_pct(k, lim[k]["limit"])
        if e:
            out[k] = e
    return out


def _describe(r) -> str:
    vals = "  ".join(f"{k}={r[k]:.4f}" for k in KEYS[r["problem"]]) if "failed" not in r else \
        f"FAILED ({r['failed']})"
    return (f"P{r['problem']} {r['discretization']:6s} {r['mesh']:9s} h={r['h_mm']:.3f} tets={r['tets']:6d} "
            f"dofs={r['dofs']:6d} κ/C={r['kappa_over_C']:g}  {vals}  newton={r['newton_iterations']} "
            f"{r['wall_s']:.1f}s")


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("config", nargs="?", default=None, help="default: configs/land2015.toml (--quick: its [quick] table)")
    ap.add_argument("--quick", action="store_true", help="the config's [quick] table: coarse meshes, < 10 min")
    ap.add_argument("--out", default=str(ROOT / "results" / "land2015" / "land2015.json"), help="the JSON file")
    args = ap.parse_args(argv)
    path = args.config or str(ROOT / "configs" / "land2015.toml")
    tables = read_study(path)
    quick = tables.pop("quick", {})
    if args.quick:
        tables = {**tables, **quick, "name": quick.get("name", tables.get("name", "land2015") + "_quick")}
    out = Path(args.out)
    data = {"name": "land2015", **tables, "out": str(out)}
    out.parent.mkdir(parents=True, exist_ok=True)
    run_options("land2015", data, outputs=str(out.parent), source=path)
    print(out, file=sys.stderr)


if __name__ == "__main__":
    main()

"""The peers, side by side: heartfem against Newton/Warp, torch-fem and JAX-FEM (issue 21, item 5).

    python -m experiments.bench_peers --out bench_peers.json [--quick]
    pip install -e '.[peers]'      # the peers (optional; each one missing is reported, not dropped)

On the same meshes, in one run, the codes' repetitions interleaved (one repetition of every code,
then the next, so that load from other jobs on the machine falls on all of them alike), medians:

* ``step`` — the explicit step on the idealised LVs (``shapes.lv_ellipsoid()``, 1326 tets, and
  ``shapes.LV_35K``, 35,136 tets; base held, Table 1 heart θ, Δt = 0.1 × Courant, float32): heartfem's
  symplectic step with damping as ``experiments.bench_step`` times it (and, where the native kernel
  would use XLA's pool, the same on one thread), against NVIDIA Newton's ``SolverSemiImplicit`` on
  Warp's CPU device (its stable neo-Hookean tets, Lamé parameters mapped to heartfem's at small
  strain: μ' = 4/3 μ, λ' = λ + 5/6 μ, Smith et al. 2018).  Check: from rest at a perturbed
  position, one step's velocities of the two codes differ by O(strain) — by ≤ 2 % at a perturbation
  of 1e-3 × the shortest edge, and ≥ 5× less than at 1e-2 (the laws agree to first order).
* ``static`` — a static St Venant–Kirchhoff solve plus the gradient of ``L = ½ Σ |u|²`` with respect
  to (λ, μ) on ``shapes.column(n)`` (bottom fixed, a force (0.5, 0, −2) spread equally over the top
  nodes, λ = 250, μ = 100, 4 load steps, float64): heartfem's ``BDF2(inertia=False,
  line_search=True, max_iter=30)`` under ``jax.value_and_grad`` (Newton on the sparse jacfwd tangent,
  the implicit-function derivative rule) against torch-fem's ``Solid`` with a ``Hyperelastic3D`` SVK
  energy (full Newton, direct sparse solve, the adjoint through ``differentiable_parameters``; torch
  on one thread unless ``--torch-threads``) and JAX-FEM's ``Problem`` with SVK's first Piola stress
  (its Newton with PETSc LU solves, ``ad_wrapper``'s adjoint at the final load step).  Check:
  displacements agree to 1e-8 of the largest displacement and the gradients to 1e-7 relative
  (heartfem's Newton stops at increments below 1e-9 × the mesh size, the peers' at a relative
  residual of 1e-10; measured 5e-11 to 3e-10 and 3e-10 to 2e-9 against heartfem, 1e-13 and
  less between the two peers).  docs/bench_peers.md has the measured table.

Each peer's import is tried first; one that cannot be imported is kept in the JSON (``peers``)
with ``available: false`` and the exact error, and its rows in the table say so.  heartfem's own
numbers always run.  First calls (compilation, kernel builds) are timed apart and not in the
medians.  Writes ``{machine, peers, settings, step, static, ratios, checks}`` through the runner
(experiments/_cli.py); ``ratios`` are peer ÷ heartfem median seconds (above 1: heartfem is faster).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from pydantic import Field

import heartfem as hf
from heartfem import forces, shapes, stability
from heartfem.app.runner import ExperimentConfig
from heartfem.app.schema import jsonable, x64
from heartfem.stepping.implicit import BDF2

from ._cli import output_file, parser, run_options

#: step meshes: name → (factory, held node set); "column" (24 tets) is for the shortened test
STEP_MESHES = {
    "lv": (lambda: shapes.lv_ellipsoid(), "BASE"),
    "lv35k": (lambda: shapes.lv_ellipsoid(**shapes.LV_35K), "BASE"),
    "column": (lambda: shapes.column(1), "bottom"),
}
TH_STEP = hf.Params(0.04, 1.6e-3, 1e-4, 1e-4)  # Table 1 heart
LAM, MU, FORCE, LOAD_STEPS = 250.0, 100.0, (0.5, 0.0, -2.0), 4  # issue 21's static column
PEERS = ("newton", "torchfem", "jax_fem")
#: the agreement the checks ask for (module docstring)
STEP_TOL, STEP_FALL = 0.02, 5.0
STATIC_U_TOL, STATIC_GRAD_TOL = 1e-8, 1e-7
JAX_FEM_MAX_ITER = 40  # Newton iterations of one JAX-FEM solve before it is reported as not converged


class Config(ExperimentConfig):
    """``out``: the JSON file (default bench_peers.json in the results folder); ``cases``: "step",
    "static"; ``step_meshes``: of STEP_MESHES; ``columns``: the n of ``shapes.column(n)`` (24 n³
    tets); ``peers``: those to try (of PEERS); ``steps``: explicit steps per timed run;
    ``repeats``: timed runs per code (interleaved); ``static_repeats``: the same for the static
    solve; ``newton_device``: Warp's device ("cpu", or "cuda:0" where a GPU is present);
    ``torch_threads``: torch's intra-op threads for torch-fem (1 by default: on the shared 2-core VM
    two OpenMP threads beside another job ran torch-fem 5–20× slower than one)."""

    out: str | None = None
    cases: list[str] = Field(default_factory=lambda: ["step", "static"], min_length=1)
    step_meshes: list[str] = Field(default_factory=lambda: ["lv", "lv35k"])
    columns: list[int] = Field(default_factory=lambda: [4, 8])
    peers: list[str] = Field(default_factory=lambda: list(PEERS))
    steps: int = Field(1000, ge=1)
    repeats: int = Field(5, ge=1)
    static_repeats: int = Field(3, ge=1)
    newton_device: str = "cpu"
    torch_threads: int = Field(1, ge=1)


# ------------------------------------------------------------------------------ machine, peers
def machine() -> dict:
    """CPU model (``lscpu``), cores, load averages, the versions timed against."""
    info = {"nproc": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend(),
            "loadavg_start": list(os.getloadavg())}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
        for key in ("Model name", "CPU(s)", "Thread(s) per core", "L2 cache", "L3 cache"):
            if key in fields:
                info[key.lower().replace(" ", "_").replace("(s)", "s")] = fields[key].strip()
    except (OSError, subprocess.SubprocessError) as exc:
        info["lscpu"] = f"{type(exc).__name__}: {exc}"
    return info


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


#: peer → (modules its case imports, distributions whose versions are reported, physics, solver)
_PEER_SPECS = {
    "newton": (("warp", "newton"), ("newton", "warp-lang"),
               "stable neo-Hookean tets (Smith et al. 2018; μ' = 4/3 μ, λ' = λ + 5/6 μ), its own rate-of-F "
               "damping k_damp = φ", "SolverSemiImplicit (symplectic Euler), a Python loop of solver.step; "
               "particles and tets only (no surface triangles, particle and triangle contact off)"),
    "torchfem": (("torch", "torchfem"), ("torch-fem", "torch"),
                 "St Venant–Kirchhoff energy through Hyperelastic3D (stress and tangent by torch.func)",
                 "Solid.solve: full Newton, direct sparse solve (scipy spsolve, or pypardiso), 4 load "
                 "increments with cutback; the gradient by its adjoint (differentiable_parameters)"),
    "jax_fem": (("jax_fem", "jax_fem.problem", "jax_fem.solver"), ("jax-fem", "petsc4py"),
                "St Venant–Kirchhoff first Piola stress through Problem.get_tensor_map (TET4, one point); the "
                "nodal load subtracted from its residual",
                "jax_fem.solver: Newton without load stepping of its own (steps 1-3 chained by initial_guess), "
                "PETSc direct LU solves; the last step under ad_wrapper (adjoint)"),
}


def probe_peers(names) -> dict:
    """``{peer: {available, error, versions, physics, solver}}``: each peer's modules imported,
    the first failure kept word for word (``"ModuleNotFoundError: No module named 'petsc4py'"``)."""
    out = {}
    for name in names:
        if name not in _PEER_SPECS:
            raise ValueError(f"unknown peer {name!r}: choose from {', '.join(PEERS)}")
        modules, dists, physics, solver = _PEER_SPECS[name]
        rec = {"available": True, "error": None, "versions": {d: _version(d) for d in dists},
               "physics": physics, "solver": solver}
        x64_before = bool(jax.config.jax_enable_x64)
        for mod in modules:
            try:
                importlib.import_module(mod)
            except Exception as exc:  # noqa: BLE001 — any failure to import is the peer's status, reported as is
                rec.update(available=False, error=f"{type(exc).__name__}: {exc}".strip())
                break
        # jax_fem.solver turns jax_enable_x64 on when imported: the other cases keep the run's setting
        jax.config.update("jax_enable_x64", x64_before)
        out[name] = rec
    return out


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _interleaved(runners: dict, repeats: int) -> dict:
    """``{name: [seconds, …]}``: one timed call of every runner per repeat, in turn."""
    times = {k: [] for k in runners}
    for _ in range(repeats):
        for k, fn in runners.items():
            times[k].append(_time(fn))
    return times


# ------------------------------------------------------------------------------ the explicit step
def _heartfem_step(mesh, held: str, steps: int, serial: bool):
    """(runner, model, x0, Δt): ``steps`` symplectic steps of the damped float32 LV, compiled."""
    was = forces._NATIVE_MIN_PARALLEL
    try:  # read at trace time: compiled into the runner
        if serial:
            forces._NATIVE_MIN_PARALLEL = 2**62
        model = hf.Scene(mesh, (hf.FixedNodes(held),), damping=True, dtype="float32").compile("symplectic")
        rng = np.random.default_rng(0)
        x0 = mesh.points + 1e-3 * mesh.min_edge_length() * rng.normal(size=mesh.points.shape)
        s0 = model.initial_state(x=x0)
        dt = 0.1 * float(stability.courant_dt(model, TH_STEP))

        def run():
            return jax.block_until_ready(hf.simulate(model, s0, TH_STEP, dt, steps, steps))

        first = _time(run)
    finally:
        forces._NATIVE_MIN_PARALLEL = was
    return run, first, model, dt


class _NewtonStep:
    """The same mesh, masses, held nodes and Δt in NVIDIA Newton: particles (heartfem's lumped
    masses; held ones inactive, mass 0) and tets (``add_tetrahedron``, mapped Lamé parameters),
    no gravity, stepped by ``SolverSemiImplicit``."""

    def __init__(self, mesh, model, dt: float, device: str, k_damp: float):
        import newton
        import warp as wp

        wp.config.quiet = True
        self.wp, self.dt = wp, dt
        pts = np.asarray(mesh.points, np.float64)
        self.held = model.held().all(axis=1)
        mass = np.asarray(model.disc.mass, np.float64)
        b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        active = int(newton.ParticleFlags.ACTIVE)
        b.add_particles([tuple(p) for p in pts], [(0.0, 0.0, 0.0)] * len(pts),
                        [0.0 if h else float(m) for h, m in zip(self.held, mass)], radius=[0.0] * len(pts),
                        flags=[0 if h else active for h in self.held])
        lam, mu = float(TH_STEP.lam), float(TH_STEP.mu)
        for t in np.asarray(mesh.tets):
            b.add_tetrahedron(*map(int, t), k_mu=4.0 / 3.0 * mu, k_lambda=lam + 5.0 / 6.0 * mu, k_damp=k_damp)
        self.model = b.finalize(device=device)
        self.model.particle_grid = None  # no particle–particle contact
        self.solver = newton.solvers.SolverSemiImplicit(self.model, enable_tri_contact=False)
        self.s0, self.s1 = self.model.state(), self.model.state()
        self.pts = pts

    def set(self, x, v=None):
        self.s0.particle_q.assign(np.asarray(x, np.float32))
        if v is None:
            self.s0.particle_qd.zero_()
        else:
            self.s0.particle_qd.assign(np.asarray(v, np.float32))

    def run(self, steps: int):
        for _ in range(steps):
            self.s0.clear_forces()
            self.solver.step(self.s0, self.s1, None, None, self.dt)
            self.s0, self.s1 = self.s1, self.s0
        self.wp.synchronize()
        return self.s0


def _step_check(name, mesh, held: str, nt_undamped: _NewtonStep, dt: float, log) -> dict:
    """One step from rest at x = X + a h ξ (a = 1e-3, 1e-2; h the shortest edge; held nodes at rest):
    max |v_newton − v_heartfem| / max |v_heartfem| for heartfem's undamped SVK step (module docstring)."""
    model = hf.Scene(mesh, (hf.FixedNodes(held),), damping=False, dtype="float32").compile("symplectic")
    rng = np.random.default_rng(1)
    xi = rng.normal(size=mesh.points.shape)
    rel = {}
    for amp in (1e-3, 1e-2):
        x0 = mesh.points + amp * mesh.min_edge_length() * xi
        x0[nt_undamped.held] = mesh.points[nt_undamped.held]
        v_hf = np.asarray(hf.simulate(model, model.initial_state(x=x0), TH_STEP, dt, 1, 1).v[-1])
        nt_undamped.set(x0)
        v_nt = nt_undamped.run(1).particle_qd.numpy()
        rel[amp] = float(np.abs(v_nt - v_hf).max() / np.abs(v_hf).max())
    ok = rel[1e-3] <= STEP_TOL and rel[1e-2] >= STEP_FALL * rel[1e-3]
    log(f"check step {name}: one step's velocities, newton vs heartfem: {rel[1e-3]:.2e} at 1e-3 h, "
        f"{rel[1e-2]:.2e} at 1e-2 h ({'ok' if ok else 'FAILED'})")
    return {"case": "step", "mesh": name, "peer": "newton", "against": "heartfem", "quantity": "max|dv|/max|v| after one step from rest",
            "value": rel[1e-3], "value_at_1e-2": rel[1e-2], "tolerance": STEP_TOL,
            "rule": f"<= {STEP_TOL} at a perturbation of 1e-3 h, and >= {STEP_FALL}x that at 1e-2 h "
                    "(the laws agree to first order in the strain)", "ok": bool(ok)}


def bench_step_case(name: str, cfg: Config, peers: dict, log) -> tuple[list, list]:
    make, held = STEP_MESHES[name]
    mesh = make()
    steps = cfg.steps
    runners, first, records, checks = {}, {}, [], []
    run, first["heartfem"], model, dt = _heartfem_step(mesh, held, steps, serial=False)
    runners["heartfem"] = run
    if mesh.n_tets > forces._NATIVE_MIN_PARALLEL:  # the default runs the native kernel on XLA's pool
        runners["heartfem_serial"], first["heartfem_serial"], _, _ = _heartfem_step(mesh, held, steps, serial=True)
    failed = {}
    if "newton" in peers and peers["newton"]["available"]:
        try:
            t0 = time.perf_counter()
            nt = _NewtonStep(mesh, model, dt, cfg.newton_device, k_damp=float(TH_STEP.phi))
            rng = np.random.default_rng(0)
            x_start = mesh.points + 1e-3 * mesh.min_edge_length() * rng.normal(size=mesh.points.shape)
            nt.set(x_start)
            nt.run(steps)
            first["newton"] = time.perf_counter() - t0  # the model build and Warp's kernel load included

            def run_newton(nt=nt, x_start=x_start):
                nt.set(x_start)
                nt.run(steps)

            runners["newton"] = run_newton
            checks.append(_step_check(name, mesh, held, _NewtonStep(mesh, model, dt, cfg.newton_device, 0.0), dt, log))
        except Exception as exc:  # noqa: BLE001 — a peer failing on the case is reported, not fatal
            failed["newton"] = f"{type(exc).__name__}: {exc}"
            log(f"step {name}: newton failed: {failed['newton']}")
    times = _interleaved(runners, cfg.repeats)
    for code, ts in times.items():
        med = float(np.median(ts))
        us = med / steps * 1e6
        records.append({"case": "step", "mesh": name, "n_tets": int(mesh.n_tets), "n_nodes": int(mesh.n_nodes),
                        "code": code, "available": True, "dtype": "float32", "steps": steps, "repeats": cfg.repeats,
                        "median_s": med, "us_per_step": us, "ns_per_tet_step": us * 1e3 / mesh.n_tets,
                        "first_call_s": first[code], "spread": float(np.ptp(ts) / med), "times_s": ts,
                        "threads": ("1 (Warp CPU kernels)" if code == "newton" and cfg.newton_device == "cpu"
                                    else "1" if code == "heartfem_serial" else
                                    f"XLA pool ({os.cpu_count()} cores)" if mesh.n_tets > forces._NATIVE_MIN_PARALLEL
                                    else "1 (below the native kernel's parallel threshold)"),
                        "device": cfg.newton_device if code == "newton" else "cpu"})
        log(f"step {name:7s} {mesh.n_tets:6d} tets {code:15s} {us:10.1f} us/step {us * 1e3 / mesh.n_tets:8.1f} "
            f"ns/tet-step (first call {first[code]:.2f} s, spread {np.ptp(ts) / med:.2f})")
    for peer in [p for p in ("newton",) if p in peers and p not in times]:
        records.append({"case": "step", "mesh": name, "n_tets": int(mesh.n_tets), "code": peer, "available": False,
                        "error": failed.get(peer, peers[peer]["error"])})
    return records, checks


# ------------------------------------------------------------------------------ the static solve
def _heartfem_static(mesh):
    """(value_and_grad runner, first-call seconds): L(λ, μ) = ½ Σ|u|² at the full load, its
    gradient by the BDF2 step's implicit derivative rule (reverse mode)."""
    load = hf.NodalLoad("top", FORCE, times=(0.0, float(LOAD_STEPS)), values=(0.0, 1.0))
    model = hf.Scene(mesh, (hf.FixedNodes("bottom"), load), damping=False, dtype="float64").compile(
        BDF2(inertia=False, line_search=True, max_iter=30))
    X = jnp.asarray(mesh.points)

    def loss(lm):
        tr = hf.simulate(model, model.initial_state(), hf.Params(lm[0], lm[1]), 1.0, LOAD_STEPS, LOAD_STEPS)
        u = tr.x[-1] - X
        return 0.5 * jnp.sum(u * u), u

    vg = jax.jit(jax.value_and_grad(loss, has_aux=True))
    lm = jnp.asarray([LAM, MU])

    def run():
        (L, u), g = jax.block_until_ready(vg(lm))
        return float(L), np.asarray(u), np.asarray(g)

    first = _time(run)
    # the message of the run, outside the timed function (a converged run says "ok")
    tr = hf.simulate(model, model.initial_state(), hf.Params(LAM, MU), 1.0, LOAD_STEPS, LOAD_STEPS)
    return run, first, tr.message


def _torchfem_static(mesh, threads: int):
    """torch-fem's run of the same problem: (runner → (L, u, ∇L)), the solver method."""
    import torch
    from torchfem import Solid
    from torchfem.materials import Hyperelastic3D
    from torchfem.sparse import resolve_method

    def psi(F, p):
        E = 0.5 * (F.T @ F - torch.eye(3, dtype=F.dtype))
        return 0.5 * p[0] * torch.trace(E) ** 2 + p[1] * torch.trace(E @ E)

    top = torch.tensor(np.array(mesh.node_sets["top"]), dtype=torch.long)
    bottom = torch.tensor(np.array(mesh.node_sets["bottom"]), dtype=torch.long)

    def run():
        prev, prev_threads = torch.get_default_dtype(), torch.get_num_threads()
        torch.set_default_dtype(torch.float64)
        torch.set_num_threads(threads)
        try:
            params = torch.tensor([LAM, MU], requires_grad=True)
            m = Solid(torch.tensor(np.array(mesh.points)), torch.tensor(np.array(mesh.tets), dtype=torch.long),
                      Hyperelastic3D(psi, params))
            m.constraints[bottom, :] = True
            m.forces[top, :] = torch.tensor(FORCE) / len(top)
            u, *_ = m.solve(increments=torch.linspace(0.0, 1.0, LOAD_STEPS + 1), differentiable_parameters=params,
                            rtol=1e-10, atol=1e-12)
            L = 0.5 * (u ** 2).sum()
            L.backward()
            return float(L.detach()), u.detach().numpy(), params.grad.numpy().copy()
        finally:
            torch.set_default_dtype(prev)
            torch.set_num_threads(prev_threads)

    return run, resolve_method(3 * mesh.n_nodes, None, True)


def _jax_fem_static(mesh):
    """JAX-FEM's run of the same problem: a ``Problem`` whose tensor map is SVK's first Piola
    stress (λ, μ as internal variables), TET4 with one point, the nodal load subtracted from its
    residual (JAX-FEM loads surfaces, not nodes); load steps 1–3 by ``solver`` from the previous
    solution, the last under ``ad_wrapper`` (its adjoint at the final equilibrium, which the
    gradient of an equilibrium needs); PETSc's direct LU (``preonly``/``lu``) for every linear
    solve: JAX-FEM's "umfpack" option is scipy's ``spsolve`` without scikit-umfpack, ~20 s a solve
    on column(8) here.  JAX-FEM's Newton has no iteration cap; this one stops after
    ``JAX_FEM_MAX_ITER`` residual evaluations in one solve and reports it as a failure."""
    import logging

    import jax_fem.solver as jfs
    from jax_fem.generate_mesh import Mesh
    from jax_fem.problem import Problem

    logging.getLogger("jax_fem").setLevel(logging.WARNING)
    pts = np.asarray(mesh.points, np.float64)
    f_ext = np.zeros_like(pts)
    top = np.asarray(mesh.node_sets["top"])
    f_ext[top] = np.asarray(FORCE) / len(top)
    z0 = float(pts[:, 2].min())  # the column's bottom face: shapes.column's "bottom" set

    class SVK(Problem):
        def custom_init(self):
            self.load, self.calls = 1.0, 0
            self.f_ext = jnp.asarray(f_ext)

        def get_tensor_map(self):
            def first_piola(u_grad, lam, mu):
                eye = jnp.eye(3)
                F = u_grad + eye
                E = 0.5 * (F.T @ F - eye)
                return F @ (lam * jnp.trace(E) * eye + 2.0 * mu * E)

            return first_piola

        def set_params(self, params):
            fe = self.fes[0]
            ones = jnp.ones((fe.num_cells, fe.num_quads))
            self.internal_vars = [params[0] * ones, params[1] * ones]

        def compute_residual(self, sol_list):
            (r,) = super().compute_residual(sol_list)
            return [r - self.load * self.f_ext]

        def newton_update(self, sol_list):
            self.calls += 1
            if self.calls > JAX_FEM_MAX_ITER:
                raise RuntimeError(f"JAX-FEM's Newton did not converge at load factor {self.load:g} within "
                                   f"{JAX_FEM_MAX_ITER} iterations (tol {opts['tol']:g}, rel_tol {opts['rel_tol']:g})")
            (r,) = super().newton_update(sol_list)
            return [r - self.load * self.f_ext]

    bottom = [lambda p: jnp.isclose(p[2], z0, atol=1e-9)] * 3
    problem = SVK(Mesh(pts, np.asarray(mesh.tets), ele_type="TET4"), vec=3, dim=3, ele_type="TET4", gauss_order=1,
                  dirichlet_bc_info=[bottom, [0, 1, 2], [lambda p: 0.0] * 3])
    if not np.array_equal(np.sort(problem.fes[0].node_inds_list[0]), np.sort(np.asarray(mesh.node_sets["bottom"]))):
        raise RuntimeError("JAX-FEM's bottom face is not shapes.column's 'bottom' node set")
    lu = {"petsc_solver": {"ksp_type": "preonly", "pc_type": "lu"}}
    opts = {**lu, "tol": 1e-12, "rel_tol": 1e-10}

    def run():
        params = jnp.asarray([LAM, MU])
        problem.set_params(params)
        sol = None
        for k in range(1, LOAD_STEPS):
            problem.load, problem.calls = k / LOAD_STEPS, 0
            sol = jfs.solver(problem, opts if sol is None else {**opts, "initial_guess": sol})
        problem.load, problem.calls = 1.0, 0
        fwd = jfs.ad_wrapper(problem, {**opts, "initial_guess": sol}, dict(lu))

        def loss(p):
            u = fwd(p)[0]
            return 0.5 * jnp.sum(u * u), u

        (L, u), g = jax.value_and_grad(loss, has_aux=True)(params)
        return float(L), np.asarray(u), np.asarray(g)

    return run


def bench_static_case(n: int, cfg: Config, peers: dict, log) -> tuple[list, list]:
    mesh = shapes.column(n)
    name = f"column({n})"
    runners, first, info, results, failed = {}, {}, {}, {}, {}
    with x64(True):
        run, first["heartfem"], message = _heartfem_static(mesh)
        runners["heartfem"] = run
        info["heartfem"] = {"solver": "BDF2(inertia=False, line_search=True, max_iter=30), 4 load steps; "
                                      "gradient: jax.value_and_grad through the implicit derivative rule",
                            "message": message}
        if "torchfem" in peers and peers["torchfem"]["available"]:
            try:
                run_t, method = _torchfem_static(mesh, cfg.torch_threads)
                threads = cfg.torch_threads
                first["torchfem"] = _time(run_t)
                runners["torchfem"] = run_t
                info["torchfem"] = {"solver": f"Solid.solve, method {method!r}, rtol 1e-10, atol 1e-12",
                                    "threads": threads}
            except Exception as exc:  # noqa: BLE001 — a peer failing on the case is reported, not fatal
                failed["torchfem"] = f"{type(exc).__name__}: {exc}"
        if "jax_fem" in peers and peers["jax_fem"]["available"]:
            try:
                t0 = time.perf_counter()
                run_j = _jax_fem_static(mesh)
                run_j()
                first["jax_fem"] = time.perf_counter() - t0  # the Problem's set-up and JAX's compiles included
                runners["jax_fem"] = run_j
                info["jax_fem"] = {"solver": "jax_fem.solver (Newton, PETSc LU) for load steps 1-3, ad_wrapper "
                                             "for the last; tol 1e-12, rel_tol 1e-10"}
            except Exception as exc:  # noqa: BLE001 — a peer failing on the case is reported, not fatal
                failed["jax_fem"] = f"{type(exc).__name__}: {exc}"
        for peer, err in failed.items():
            log(f"static {name}: {peer} failed: {err}")
        times = {k: [] for k in runners}
        for _ in range(cfg.static_repeats):
            for k, fn in runners.items():
                t = time.perf_counter()
                results[k] = fn()
                times[k].append(time.perf_counter() - t)
    records, checks = [], []
    for code, ts in times.items():
        med = float(np.median(ts))
        L, u, g = results[code]
        records.append({"case": "static", "mesh": name, "n_tets": int(mesh.n_tets), "n_nodes": int(mesh.n_nodes),
                        "code": code, "available": True, "dtype": "float64", "repeats": cfg.static_repeats,
                        "median_s": med, "first_call_s": first.get(code), "spread": float(np.ptp(ts) / med),
                        "times_s": ts, "loss": L, "grad": [float(q) for q in g],
                        "max_displacement": float(np.abs(u).max()), **info.get(code, {})})
        log(f"static {name:10s} {mesh.n_tets:6d} tets {code:10s} {med:8.3f} s (first call {first.get(code, 0.0):.2f} s, "
            f"spread {np.ptp(ts) / med:.2f}) L = {L:.10g}, dL/d(λ, μ) = ({g[0]:.6g}, {g[1]:.6g})")
    for peer in [p for p in ("torchfem", "jax_fem") if p in peers and p not in times]:
        records.append({"case": "static", "mesh": name, "n_tets": int(mesh.n_tets), "code": peer, "available": False,
                        "error": failed.get(peer, peers[peer]["error"])})
    _, u_hf, g_hf = results["heartfem"]
    pairs = [(p, "heartfem") for p in ("torchfem", "jax_fem") if p in results]
    if "torchfem" in results and "jax_fem" in results:  # where heartfem's Newton tolerance is the gap
        pairs.append(("jax_fem", "torchfem"))
    for peer, ref in pairs:
        _, u_hf, g_hf = results[ref]
        _, u_p, g_p = results[peer]
        du = float(np.abs(u_p - u_hf).max() / np.abs(u_hf).max())
        dg = float(np.max(np.abs(g_p - g_hf) / np.abs(g_hf)))
        ok = du <= STATIC_U_TOL and dg <= STATIC_GRAD_TOL
        checks.append({"case": "static", "mesh": name, "peer": peer, "against": ref,
                       "quantity": "max|Δu|/max|u|; max relative Δ∇L",
                       "value": du, "grad_value": dg, "tolerance": STATIC_U_TOL, "grad_tolerance": STATIC_GRAD_TOL,
                       "ok": bool(ok)})
        log(f"check static {name}: {peer} vs {ref}: displacement {du:.2e} (≤ {STATIC_U_TOL:g}), "
            f"gradient {dg:.2e} (≤ {STATIC_GRAD_TOL:g}) ({'ok' if ok else 'FAILED'})")
    return records, checks


# ------------------------------------------------------------------------------ the run
def ratios(records: list[dict]) -> list[dict]:
    """Peer ÷ heartfem median seconds per case and mesh (above 1: heartfem is faster); a peer also
    against heartfem on one thread where that was timed."""
    base = {(r["case"], r["mesh"], r["code"]): r for r in records if r.get("available")}
    out = []
    for (case, mesh, code), r in base.items():
        if code.startswith("heartfem"):
            continue
        for ref in ("heartfem", "heartfem_serial"):
            if (case, mesh, ref) in base:
                out.append({"case": case, "mesh": mesh, "n_tets": r["n_tets"], "peer": code, "against": ref,
                            "ratio": r["median_s"] / base[case, mesh, ref]["median_s"]})
    return out


def table(result: dict) -> str:
    """The Markdown table of docs/bench_peers.md from a run's JSON object: one row per case, mesh
    and peer, the peer's median against heartfem's (and heartfem on one thread where timed), the
    check, or the peer's error."""
    rows = ["| case | mesh | tets | peer (version) | peer | heartfem | ratio peer/heartfem | check |",
            "|---|---|---|---|---|---|---|---|"]
    recs = result["step"] + result["static"]
    by = {(r["case"], r["mesh"], r["code"]): r for r in recs}
    checks = {(c["case"], c["mesh"], c["peer"]): c for c in result["checks"] if c.get("against", "heartfem") == "heartfem"}
    unit = {"step": lambda r: f"{r['us_per_step']:.1f} µs/step", "static": lambda r: f"{r['median_s']:.3g} s"}
    for r in recs:
        if r["code"].startswith("heartfem"):
            continue
        peer = result["peers"].get(r["code"], {})
        ver = ", ".join(f"{k} {v}" for k, v in peer.get("versions", {}).items() if v) or "not installed"
        hf_ = by.get((r["case"], r["mesh"], "heartfem"))
        serial = by.get((r["case"], r["mesh"], "heartfem_serial"))
        if not r.get("available"):
            rows.append(f"| {r['case']} | {r['mesh']} | {r['n_tets']:,} | {r['code']} ({ver}) | unavailable: "
                        f"`{r['error']}` | {unit[r['case']](hf_) if hf_ else ''} | — | — |")
            continue
        ratio = f"{r['median_s'] / hf_['median_s']:.2f}×"
        base = unit[r["case"]](hf_)
        if serial:
            ratio += f" ({r['median_s'] / serial['median_s']:.2f}× one thread)"
            base += f" ({unit[r['case']](serial)} one thread)"
        c = checks.get((r["case"], r["mesh"], r["code"]))
        chk = "" if c is None else (f"{c['value']:.1e}" + (f", ∇ {c['grad_value']:.1e}" if "grad_value" in c else
                                                           f" (1e-2 h: {c['value_at_1e-2']:.1e})")
                                    + (" ok" if c["ok"] else " FAILED"))
        rows.append(f"| {r['case']} | {r['mesh']} | {r['n_tets']:,} | {r['code']} ({ver}) | {unit[r['case']](r)} | "
                    f"{base} | {ratio} | {chk} |")
    return "\n".join(rows)


def run(cfg: Config, ctx) -> dict:
    for case in cfg.cases:
        if case not in ("step", "static"):
            raise ValueError(f"cases: unknown case {case!r}: choose from 'step', 'static'")
    for m in cfg.step_meshes:
        if m not in STEP_MESHES:
            raise ValueError(f"step_meshes: unknown mesh {m!r}: choose from {', '.join(STEP_MESHES)}")
    mach = machine()
    peers = probe_peers(cfg.peers)
    for name, p in peers.items():
        ctx.log(f"peer {name}: " + (f"available, {p['versions']}" if p["available"] else f"UNAVAILABLE: {p['error']}"))
    records, checks = [], []
    if "step" in cfg.cases:
        for m in cfg.step_meshes:
            r, c = bench_step_case(m, cfg, peers, ctx.log)
            records += r
            checks += c
    if "static" in cfg.cases:
        for n in cfg.columns:
            r, c = bench_static_case(n, cfg, peers, ctx.log)
            records += r
            checks += c
    rat = ratios(records)
    for q in rat:
        ctx.log(f"ratio {q['case']:6s} {q['mesh']:10s} {q['peer']:9s} / {q['against']:15s} {q['ratio']:7.2f}x")
    mach["loadavg_end"] = list(os.getloadavg())
    result = {"machine": mach, "peers": peers,
              "settings": {"steps": cfg.steps, "repeats": cfg.repeats, "static_repeats": cfg.static_repeats,
                           "newton_device": cfg.newton_device, "torch_threads": cfg.torch_threads, "step_params": list(map(float, TH_STEP)),
                           "static": {"lam": LAM, "mu": MU, "force": FORCE, "load_steps": LOAD_STEPS},
                           "tolerances": {"step": STEP_TOL, "step_fall": STEP_FALL, "static_u": STATIC_U_TOL,
                                          "static_grad": STATIC_GRAD_TOL}},
              "step": [r for r in records if r["case"] == "step"],
              "static": [r for r in records if r["case"] == "static"],
              "ratios": rat, "checks": checks}
    ctx.log("\n" + table(result))
    path = output_file(ctx, cfg.out, "bench_peers.json")
    with open(path, "w") as f:
        json.dump(jsonable(result), f, indent=1)
    return {"records": len(records), "ratios": rat, "unavailable": {k: p["error"] for k, p in peers.items()
                                                                     if not p["available"]},
            "checks_ok": all(c["ok"] for c in checks)}


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--quick", action="store_true",
                    help="the small meshes only (lv, column(4)), 200 steps, 3 repeats, 2 static repeats")
    ap.add_argument("--cases", default="step,static")
    ap.add_argument("--step-meshes", default=None, help="comma-separated, of " + ", ".join(STEP_MESHES))
    ap.add_argument("--columns", default=None, help="comma-separated n of shapes.column(n)")
    ap.add_argument("--peers", default=",".join(PEERS), help="comma-separated, of " + ", ".join(PEERS) + " (or none)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None, help="explicit steps per timed run (default 1000)")
    ap.add_argument("--newton-device", default="cpu")
    ap.add_argument("--torch-threads", type=int, default=1)
    args = ap.parse_args(argv)
    opts = {"out": args.out, "cases": args.cases.split(","), "newton_device": args.newton_device,
            "torch_threads": args.torch_threads,
            "peers": [p for p in args.peers.split(",") if p and p != "none"]}
    if args.quick:
        opts.update(step_meshes=["lv"], columns=[4], steps=200, repeats=3, static_repeats=2)
    if args.step_meshes is not None:
        opts["step_meshes"] = [m for m in args.step_meshes.split(",") if m]
    if args.columns is not None:
        opts["columns"] = [int(n) for n in args.columns.split(",") if n]
    if args.steps is not None:
        opts["steps"] = args.steps
    if args.repeats is not None:
        opts["repeats"] = opts["static_repeats"] = args.repeats
    run_options("bench_peers", opts, outputs=Path(args.out).parent)


if __name__ == "__main__":
    main()

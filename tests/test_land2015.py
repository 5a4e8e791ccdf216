"""Land et al. 2015 cardiac-mechanics benchmark (issue 17 item 6; experiments/land2015.py, docs/land2015.md).

Problem 1 (the Guccione beam) at meshes the suite affords.  Linear tets (60 n³ tets, n ≤ 4) lock
under the near-incompressible bulk penalty (κ/C = 1000): the 1 % test is a strict xfail with the
measured error, and the passing tests assert what they do — convergence from below and a deflection
that falls as κ/C grows at a fixed mesh.  Quadratic tets (P2) at n = 2 are within 5 % and
converge towards the consensus; their 1 % (the Richardson limit over n = 1, 2, 3 is 4.1714 mm,
+0.04 %) needs n = 3, a few minutes here, so it is measured in the experiment and the affordable
mesh's 1 % is a strict xfail.  Problem 2 (the inflated LV) against the benchmark's consensus on
663 tets at κ/C = 1000: the locking-free ANP tet converges, where linear tets do not, but is not
within 1 % (strict xfail with the error); isoparametric quadratic tets put both apex z positions
(the benchmark's reported quantity) within 1 %, though not yet the apex descent (a strict xfail).
The benchmark's own fibre field (problem 3) is checked against its definition.
"""

import jax
import numpy as np
import pytest

from experiments import land2015 as L
from experiments.multiresolution import richardson

CONSENSUS = L.CONSENSUS["p1_deflection_z"]["value"]  # 4.17 mm (median of the paper's 23: 4.1681)


def _x64(fn):
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        return fn()
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.fixture(scope="module")
def beam():
    """Problem 1's reported z of (10, 0.5, 1) [mm] by (order, n, κ/C): linear tets at n = 1, 2, 4
    (κ/C = 1000) and κ/C = 10, 100 at n = 2; quadratic tets at n = 1, 2 (κ/C = 1000) — ≈ 60 s on
    2 cores, more when they are shared."""

    def compute():
        out = {}
        for order, n, ratio, steps in ((1, 1, 1000.0, 2), (1, 2, 1000.0, 2), (1, 4, 1000.0, 2), (1, 2, 100.0, 2),
                                       (1, 2, 10.0, 2), (2, 1, 1000.0, 16), (2, 2, 1000.0, 16)):
            mesh, clamp = L.beam_mesh(n, order)
            row = L.solve_problem(1, mesh, kappa_over_C=ratio, load_steps=steps, clamp=clamp)
            assert "failed" not in row, row
            out[order, n, ratio] = row["p1_deflection_z"]
        return out

    return _x64(compute)


def _deflection_error(z):
    return ((z - 1.0) - (CONSENSUS - 1.0)) / (CONSENSUS - 1.0)


@pytest.mark.xfail(strict=True, reason="volumetric locking: linear tets at κ/C = 1000 give z = 1.28 mm at "
                   "n = 4 (3840 tets) against the consensus 4.17 mm, a deflection error of −91 %")
def test_problem1_linear_tets_within_one_percent_of_the_consensus(beam):
    assert abs(_deflection_error(beam[1, 4, 1000.0])) <= 0.01


@pytest.mark.xfail(strict=True, reason="P2 at the suite's mesh n = 2 (480 tets) gives z = 4.0443 mm, −4.0 % of "
                   "the deflection; the P2 Richardson limit over n = 1, 2, 3 (4.1714 mm, +0.04 %) and n = 4 "
                   "(4.1297 mm, −1.3 %) are measured in experiments.land2015 (n = 3: minutes here)")
def test_problem1_quadratic_tets_within_one_percent_of_the_consensus(beam):
    assert abs(_deflection_error(beam[2, 2, 1000.0])) <= 0.01


def test_problem1_quadratic_tets_converge_towards_the_consensus(beam):
    """P2 at n = 1, 2 (60, 480 tets): 3.780, 4.044 mm (−12.3 %, −4.0 %), from below; at 480 tets
    P2 is more than ten times nearer the consensus than linear tets at 3840 (−91 %)."""
    z1, z2 = beam[2, 1, 1000.0], beam[2, 2, 1000.0]
    assert 1.0 < z1 < z2 < CONSENSUS
    assert abs(_deflection_error(z2)) < 0.05
    assert abs(_deflection_error(z2)) < 0.1 * abs(_deflection_error(beam[1, 4, 1000.0]))
    assert abs(_deflection_error(z2)) < 0.5 * abs(_deflection_error(z1))  # better than first order in h


def test_problem1_linear_tets_converge_from_below(beam):
    """Locked linear tets are too stiff: the deflection grows with every refinement and stays below
    the consensus (measured 1.09, 1.13, 1.28 mm for n = 1, 2, 4: far from converged)."""
    z = [beam[1, n, 1000.0] for n in (1, 2, 4)]
    assert z[0] < z[1] < z[2] < CONSENSUS
    assert z[2] - z[1] > 0.0  # still moving: the series has not converged
    assert 1.0 < z[0]  # the beam does bend upwards (the follower pressure on z = 0 pushes +z)


def test_problem1_deflection_falls_as_the_bulk_penalty_grows(beam):
    """At a fixed mesh (n = 2) the answer depends on κ/C — the signature of volumetric locking —
    and monotonically: κ/C = 10, 100, 1000 give 2.771, 1.514, 1.130 mm (measured; 3.76, 2.25, 1.28
    at n = 4)."""
    z = [beam[1, 2, r] for r in (10.0, 100.0, 1000.0)]
    assert z[0] > z[1] > z[2]
    assert z[2] - 1.0 < 0.35 * (z[0] - 1.0)


def test_richardson_limit_for_any_mesh_ratio():
    """f(h) = L + c hᵖ on h = 1, 1/2, 1/3 (the P2 beam's series) gives back L and p; on halving
    meshes it equals experiments.multiresolution.richardson; a non-monotone sequence is refused."""
    for p in (1.0, 1.6, 3.0):
        h = np.array([1.0, 0.5, 1.0 / 3.0])
        lim, order = L.richardson_h(h, 4.17 - 0.4 * h**p)
        assert lim == pytest.approx(4.17, abs=1e-9) and order == pytest.approx(p, abs=1e-9)
    f = [1.0, 1.5, 1.7]
    lim, order = L.richardson_h([1.0, 0.5, 0.25], f)
    ref, p_ref = richardson([f[0]], [f[1]], [f[2]])
    assert lim == pytest.approx(float(ref[0])) and order == pytest.approx(float(p_ref))
    with pytest.raises(ValueError):
        L.richardson_h([1.0, 0.5, 0.25], [1.0, 1.5, 1.4])


@pytest.fixture(scope="module")
def lv_anp():
    """Problem 2 on the ANP linear tet at level 0 with one transmural cell (663 tets, 236 nodes),
    κ/C = 1000 (≈ 15 s on 2 cores)."""
    mesh = L.lv_mesh(0, 1)
    return _x64(lambda: L.solve_problem(2, mesh, kappa_over_C=1000.0, load_steps=10, formulation="anp"))


@pytest.mark.xdist_group("test_land2015-lv_anp")  # the fixture computed once, on one worker
def test_problem2_locking_free_tets_converge_near_incompressibility(lv_anp):
    """At κ/C = 1000, where linear tets' Newton fails on the LV (docs/land2015.md), the ANP tet
    converges, and both apexes descend within 8 % of the consensus (measured endo −26.336 mm,
    −2.9 % of the consensus descent 9.612 mm; epi −28.858, +7.0 % of 8.279)."""
    assert "failed" not in lv_anp, lv_anp
    for key in ("p2_endo_apex_z", "p2_epi_apex_z"):
        assert abs(L.error_pct(key, lv_anp[key])) < 8.0
    assert lv_anp["p2_epi_apex_z"] < lv_anp["p2_endo_apex_z"] < -17.0


@pytest.mark.xfail(strict=True, reason="663 ANP tets give endo −26.336 (−2.9 %) and epi −28.858 mm (+7.0 %) "
                   "against the consensus −26.612 / −28.279 (of the apex descent); P2 at the same 663 tets: "
                   "+2.4 % / +0.95 % (test_problem2_quadratic_tets_…, docs/land2015.md)")
@pytest.mark.xdist_group("test_land2015-lv_anp")
def test_problem2_within_one_percent_of_the_consensus(lv_anp):
    for key in ("p2_endo_apex_z", "p2_epi_apex_z"):
        assert abs(L.error_pct(key, lv_anp[key])) <= 1.0


def _z_error_pct(key, z):
    """Error [%] of an apex z position against the consensus z, relative to |z| — the quantity the
    benchmark tabulates, and the measure in which its codes agree within 0.2 % (docs/land2015.md)."""
    ref = L.CONSENSUS[key]["value"]
    return 100.0 * (z - ref) / abs(ref)


@pytest.fixture(scope="module")
def lv_p2():
    """Problem 2 on isoparametric quadratic tets (``lv_ellipsoid(order=2)``, every mid-edge node at
    the wall map's image of its edge's mean parameters) at level 0 with one transmural cell (663 tets,
    1368 nodes), κ/C = 1000, 4 initial load increments (106 Newton iterations; ≈ 63 s of CPU, 49 user
    + 14 system, on the shared 2-core VM; 10 increments give the same apexes to 10⁻¹⁰ mm in 125)."""
    mesh = L.lv_mesh(0, 1, order=2)
    return _x64(lambda: L.solve_problem(2, mesh, kappa_over_C=1000.0, load_steps=4))


@pytest.mark.slow
@pytest.mark.xdist_group("test_land2015-lv_p2")
def test_problem2_quadratic_tets_within_one_percent_of_the_consensus(lv_p2):
    """The apex z positions the benchmark reports, within 1 % of the consensus −26.612 / −28.279 mm
    (measured −26.846, −0.88 %; −28.357, −0.28 %), and the descent of both apexes within 3 % of the
    consensus descent 9.612 / 8.279 mm (measured +2.4 %, +0.95 %: too much descent, the sign of the
    remaining compressibility of κ/C = 1000 and of the coarse wall).  Two transmural cells (1326
    tets, 242 s of CPU) give −0.55 % / −0.08 % in z and +1.5 % / +0.26 % in the descent."""
    assert "failed" not in lv_p2, lv_p2
    for key in ("p2_endo_apex_z", "p2_epi_apex_z"):
        assert abs(_z_error_pct(key, lv_p2[key])) <= 1.0
        assert 0.0 < L.error_pct(key, lv_p2[key]) < 3.0
    assert lv_p2["p2_epi_apex_z"] < lv_p2["p2_endo_apex_z"] < -17.0


@pytest.mark.xfail(strict=True, reason="P2 at 663 tets moves the endo apex 2.4 % more than the consensus descent "
                   "9.612 mm (epi +0.95 % of 8.279 mm); at 1326 tets (two transmural cells, 242 s of CPU) +1.5 % "
                   "/ +0.26 %, at κ/C = 3000 on 1326 tets +1.38 % / −0.05 %, level 1 (5460 tets) +1.22 % / +0.61 % "
                   "(docs/land2015.md)")
@pytest.mark.slow
@pytest.mark.xdist_group("test_land2015-lv_p2")
def test_problem2_quadratic_tets_descent_within_one_percent_of_the_consensus(lv_p2):
    for key in ("p2_endo_apex_z", "p2_epi_apex_z"):
        assert abs(L.error_pct(key, lv_p2[key])) <= 1.0


def test_benchmark_fibres_follow_the_benchmark_definition():
    """f₀ = sin α x_u/|x_u| + cos α x_v/|x_v|, α = 90° − 180° t: longitudinal (apex → base) on the
    endocardium, circumferential (counter-clockwise about +z) mid-wall, −longitudinal on the
    epicardium; frames orthonormal."""
    rng = np.random.default_rng(3)
    t = np.array([0.0, 0.5, 1.0, 0.25])
    u = -rng.uniform(0.3, 2.8, size=4)  # below the base, away from the apex axis
    v = rng.uniform(-np.pi, np.pi, size=4)
    rs, rl = 7.0 + 3.0 * t, 17.0 + 3.0 * t
    pts = np.stack([rs * np.sin(u) * np.cos(v), rs * np.sin(u) * np.sin(v), rl * np.cos(u)], axis=1)
    fr = L.benchmark_fibres(pts)
    np.testing.assert_allclose(fr @ np.swapaxes(fr, 1, 2), np.broadcast_to(np.eye(3), fr.shape), atol=1e-12)
    xu = np.stack([rs * np.cos(u) * np.cos(v), rs * np.cos(u) * np.sin(v), -rl * np.sin(u)], axis=1)
    xu /= np.linalg.norm(xu, axis=1, keepdims=True)
    phi = np.arctan2(pts[:, 1], pts[:, 0])
    e_circ = np.stack([-np.sin(phi), np.cos(phi), np.zeros(4)], axis=1)
    np.testing.assert_allclose(fr[0, 0], xu[0], atol=1e-9)  # endo: +90°
    np.testing.assert_allclose(fr[1, 0], e_circ[1], atol=1e-9)  # mid-wall: 0°
    np.testing.assert_allclose(fr[2, 0], -xu[2], atol=1e-9)  # epi: −90°
    a = np.deg2rad(45.0)
    np.testing.assert_allclose(fr[3, 0], np.sin(a) * xu[3] + np.cos(a) * e_circ[3], atol=1e-9)
    assert np.all(xu[:, 2] > 0)  # x_u points towards the base

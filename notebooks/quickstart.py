# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # jaxcrack quick start: a crack and an invasion-percolation cluster
#
# jaxcrack simulates the drying of a cohesionless paste as in S. Kitsunezaki, *Cracking
# condition of cohesionless porous materials in drying processes*, Phys. Rev. E **87**, 052805
# (2013). A cross-section of the layer is a triangular lattice of elastic cells; air invades
# the wet cells one at a time as the pore pressure `p` rises. Depending on the Griffith-like
# parameter `Gamma` (eq. Gamma of the paper), the dry region grows like a **crack** (small
# `Gamma`: stress concentrates at the tip of the dry region) or like ordinary **invasion
# percolation** (large `Gamma`: the disorder of the drying resistances `gamma_m` decides).
#
# This notebook
#
# 1. builds a lattice,
# 2. runs a small crack-like case and a small IP-like case,
# 3. plots both in the style of the paper's Figs. 2 and 3,
# 4. compares the first flip with the analytic onset pressure,
# 5. saves a run to a directory and loads it back,
# 6. differentiates event pressures in K and G, and recovers K and G from a run (calibration).
#
# Everything is in the paper's scaled units (pressures in `p_gamma`, lengths in cell edges).
# The lattice is `N x N` vertices; set the environment variable `JAXCRACK_NOTEBOOK_N` to change
# it (the test suite runs this notebook at `N = 6`).

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)  # float64 is required: margins are ~1e-6

import matplotlib.pyplot as plt
import numpy as np

import jaxcrack as jc
from jaxcrack import analytic, plot

N = int(os.environ.get("JAXCRACK_NOTEBOOK_N", "16"))
print("jaxcrack", jc.__version__, "| jax", jax.__version__, "| backend", jax.default_backend())

# %% [markdown]
# ## 1. The lattice
#
# Vertex row 0 is the free top surface (in contact with air), the last row is clamped, and the
# lattice is periodic sideways. `TriangularLattice(nx, ny)` holds only static geometry (NumPy
# arrays); cell `m` of strip `i` has index `2 ny i + 2 j + (0 down | 1 up)`.

# %%
lat = jc.TriangularLattice(N, N)
print(f"{lat.nx} x {lat.ny} vertices, {lat.num_cells} cells of area dV = {lat.dV:.4f}")
print(f"thickness H = {lat.H:.3f} cell edges, {int(lat.top_cells.sum())} cells touch the air")

# %% [markdown]
# ## 2. Two materials
#
# Both have the same elasticity `K = 1e4`, `G = 1e3`. The crack-like one has a narrow
# disorder `dgamma = 1e-3`, the IP-like one a wide `dgamma = 0.1`. `Gamma` measures disorder
# against elastic stress concentration: small for the first, large for the second. (`G = 0`
# would give plain invasion percolation exactly, `Gamma = inf`.)

# %%
cases = {
    "crack-like": jc.Params(K=1e4, G=1e3, dgamma=1e-3),
    "IP-like": jc.Params(K=1e4, G=1e3, dgamma=0.1),
}
for name, prm in cases.items():
    Gamma = float(analytic.gamma_parameter(prm.K, prm.G, prm.dgamma))
    print(f"{name:11s} K={prm.K:g} G={prm.G:g} dgamma={prm.dgamma:g}: Gamma = {Gamma:.3g}")

# %% [markdown]
# ## 3. Run both
#
# `simulate` starts one pressure step below the analytic onset, raises `p` in steps of
# `dp = dgamma/500`, relaxes the lattice after every step and flip, and stops here once the
# deepest dry cell reaches half the thickness (`stop_depth=0.5`). The first call compiles the
# step function (a few seconds); `K`, `G` and `dgamma` are traced, so the second case reuses it.

# %%
results = {}
for seed, (name, prm) in enumerate(cases.items()):
    gamma = jc.random_gamma(seed, lat, prm.dgamma)
    res = jc.simulate(lat, gamma, prm, stop_depth=0.5, snapshot_every=4, progress=False)
    results[name] = res
    obs = res.observables
    print(
        f"{name:11s}: {res.n_events:3d} events, stop: {res.stop_reason}, dry fraction "
        f"{obs.dry_fraction[-1]:.3f}, X_max {obs.X_max[-1]:.2f}, all converged: "
        f"{res.all_converged}"
    )

# %% [markdown]
# ## 4. The first flip and the analytic onset pressure
#
# In the all-wet uniaxial state (eq. Ua) a surface cell dries once
# `p (1 + U_a(p)) >= gamma_m` (eq. air invasion condition). The first flip must be the surface
# cell of smallest `gamma` at the first grid pressure past that onset `p_c`: at most one step
# `dp` above it.

# %%
for name, res in results.items():
    prm = res.params
    top = np.flatnonzero(lat.top_cells)
    gmin = float(np.min(res.gamma[top]))
    p_c = float(analytic.onset_pressure(prm.K, prm.G, nu=prm.nu, gamma_min=gmin))
    p_first = float(res.events.p[0])
    print(
        f"{name:11s}: analytic p_c = {p_c:.9f}, first flip at p = {p_first:.9f} "
        f"(difference {(p_first - p_c) / prm.dp:.2f} dp), cell {res.events.cell[0]} "
        f"= argmin surface gamma: {res.events.cell[0] == top[np.argmin(res.gamma[top])]}"
    )
    assert -1e-12 <= p_first - p_c <= prm.dp + 1e-12

# %% [markdown]
# ## 5. Figures
#
# Snapshots in the style of Fig. 3: the deformation is magnified 5x, gray is the volumetric
# strain on `[U_i - dU, U_i + dU]` (`dU = 1/(6 sqrt(10 K))`), dry cells are outlined in red,
# and the corner label is `(p - 1)/dgamma`. The crack-like case dries a narrow path straight
# down; the IP-like case dries a ragged cluster along the weakest cells.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 5), layout="constrained")
for ax, (name, res) in zip(axes, results.items(), strict=True):
    s = res.snapshots[-1]
    plot.plot_snapshot(lat, s.u, s.phi, s.p, res.params, ax=ax)
    ax.set_title(f"{name}: after {s.event} events", fontsize=10)
plt.show()

# %% [markdown]
# Fig. 2 style: dry fraction and `X_max` against `(p - 1)/dgamma`; the dashed line is the
# analytic onset. A crack runs down at almost constant pressure (a vertical jump of `X_max`),
# while the IP cluster needs the pressure to rise through the disorder.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
for ax, (name, res) in zip(axes, results.items(), strict=True):
    plot.plot_drying_curves(res, ax=ax)
    ax.set_title(name)
plt.show()

# %% [markdown]
# `Delta X = sqrt(2 X_1 - X_0^2)` against the mean dry depth `X_0` (Fig. 6): the slope
# `alpha'` is about 1 for cracks and about 0.5 for invasion percolation. On a lattice this
# small the fit rests on a handful of points; use `N >= 40` and several seeds
# (`simulate_batch`) for numbers worth quoting.

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
for ax, (name, res) in zip(axes, results.items(), strict=True):
    plot.plot_delta_x(res, ax=ax)
    ax.set_title(name)
plt.show()

# %% [markdown]
# ## 6. Result files
#
# The command line `jaxcrack run` writes a run directory with crash-safe checkpoints
# (`jaxcrack resume DIR` continues a killed run exactly). From Python, `save_run` writes any
# result in the same format and `load_run` reads it back as the same `SimulationResult`. The
# files are plain JSON, `.npy` and `.npz`: NumPy opens them without jaxcrack.

# %%
import tempfile
from pathlib import Path

with tempfile.TemporaryDirectory() as tmp:
    run_dir = Path(tmp) / "crack"
    jc.save_run(results["crack-like"], run_dir)
    back = jc.load_run(run_dir)
    assert np.array_equal(back.events.cell, results["crack-like"].events.cell)
    assert np.array_equal(back.events.margin, results["crack-like"].events.margin)
    print(sorted(str(p.relative_to(run_dir)) for p in run_dir.rglob("*") if p.is_file()))
    with np.load(next((run_dir / "checkpoints").glob("*.npz"))) as z:
        print("checkpoint arrays:", ", ".join(z.files[:12]), "...")

# %% [markdown]
# ## 7. Sensitivity in K and G
#
# A flip sequence is piecewise constant in `K` and `G`, so `jaxcrack.sensitivity`
# differentiates the continuous quantities instead. Here it differentiates the pressure of the
# next event from a quiet all-wet state just below the onset. The result should equal the
# implicit-function derivative of the analytic onset pressure (eq. air invasion condition)
# for the smallest surface `gamma`. `vmap` maps the same derivative over several values of `K`.

# %%
import jax.numpy as jnp

from jaxcrack import sensitivity

crack = results["crack-like"]
K0, G0 = crack.params.K, crack.params.G
gam = jnp.asarray(crack.gamma)
p_quiet = (
    float(jc.analytic.onset_pressure(K0, G0, gamma_min=float(gam[lat.top_cells].min()))) - 1e-3
)
u_quiet = jc.analytic.uniaxial_displacement(lat, p_quiet, K0, G0)
phi0 = jnp.zeros(lat.num_cells)


def next_p(K):
    pr = jc.Params(K, G0, crack.params.dgamma)
    return sensitivity.next_event_pressure(lat, u_quiet, phi0, p_quiet, gam, pr).p


g_min = float(gam[lat.top_cells].min())
print("dp_next/dK  (relaxed lattice):", float(jax.grad(next_p)(K0)))
print(
    "dp_onset/dK (closed form):    ",
    float(jax.grad(lambda K: sensitivity.onset_pressure(K, G0, gamma_min=g_min))(K0)),
)
Ks = jnp.array([0.5, 1.0, 2.0]) * K0
print(
    "dp_onset/dK over K (vmap):",
    jax.vmap(jax.grad(lambda K: sensitivity.onset_pressure(K, G0, gamma_min=g_min)))(Ks),
)

# %% [markdown]
# Next steps: `jaxcrack demo --out demo_out` runs the README's demo (24 x 24) from the shell,
# `jaxcrack run --help` lists every option, and `jaxcrack plot DIR --movie` makes an animated
# GIF of a run's snapshots.

# %% [markdown]
# ## 8. Calibration: recover K and G from an observed run
#
# `jaxcrack.calibrate` solves the inverse problem: given the flips of a run (which cell, at
# which grid pressure), which `K` and `G` explain them? Each *leading* event (the first flip at
# a new pressure) is predicted from the observed state before it, with the exact derivative of
# the predicted pressure in `(log K, log G)`; the observed pressure is known only to within one
# grid step `dp`, which sets the error model. Here an IP-like run with known `(K, G)` and a fine
# `dp` is fitted from a start that is a factor 3 off in both. docs/calibration.md has the
# method and the measured accuracy.

# %%
from jaxcrack import calibrate, observation

Kt, Gt, dgt = 1e4, 1e3, 1e-2
truth_run = jc.simulate(
    lat,
    jc.random_gamma(1, lat, dgt),
    jc.Params(Kt, Gt, dgt, dp=dgt / 500 / 100),
    max_events=min(40, lat.num_cells // 3),
    progress=False,
)
obs = observation.from_result(truth_run)
cal = calibrate.fit(obs, 3 * Kt, Gt / 3)
print(cal.summary(title="IP-like run"))
for name, est, se, true in zip(cal.names, cal.theta, cal.stderr, np.log([Kt, Gt]), strict=True):
    print(f"{name}: estimate - truth = {est - true:+.2e} = {(est - true) / se:+.2f} std. errors")
fig = plot.plot_calibration(cal, truth=(Kt, Gt))
fig

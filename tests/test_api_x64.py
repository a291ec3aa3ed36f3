"""Every public function refuses to run without float64 (issue 14): called with x64 off, in a
subprocess, each one raises the RuntimeError of jaxcrack._checks.require_x64 before it looks at
its arguments. With x64 on, the checks do not get in the way of jit, vmap and grad."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxcrack as jc

# Classes (containers, option objects, the static lattice geometry), exceptions and constants
# hold no floating-point computation of their own; every function does.
CODE = r"""
import inspect, json
import jaxcrack as jc
from jaxcrack import analytic, observables, sensitivity

report = {}
for modname, mod in [("jaxcrack", jc), ("analytic", analytic), ("observables", observables),
                     ("sensitivity", sensitivity)]:
    for name in mod.__all__:
        f = getattr(mod, name)
        if not inspect.isfunction(f):
            continue
        sig = inspect.signature(f)
        args = [None for p in sig.parameters.values()
                if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        kw = {p.name: None for p in sig.parameters.values()
              if p.default is p.empty and p.kind is p.KEYWORD_ONLY}
        try:
            f(*args, **kw)
            report[f"{modname}.{name}"] = "returned"
        except RuntimeError as e:
            report[f"{modname}.{name}"] = "refused" if "jax_enable_x64" in str(e) else repr(e)
        except Exception as e:
            report[f"{modname}.{name}"] = f"{type(e).__name__}: {e}"[:200]
print(json.dumps(report))
"""


def test_every_public_function_refuses_float32():
    env = {"JAX_ENABLE_X64": "0", "JAX_PLATFORMS": "cpu", "PATH": ""}
    out = subprocess.run(
        [sys.executable, "-c", CODE], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    for must in (
        "jaxcrack.margins",
        "jaxcrack.energy",
        "jaxcrack.strain",
        "jaxcrack.volumetric_strain",
        "jaxcrack.c_of_L",
        "jaxcrack.relax",
        "jaxcrack.simulate",
        "analytic.onset_pressure",
        "sensitivity.onset_pressure",
    ):
        assert must in report
    bad = {k: v for k, v in report.items() if v != "refused"}
    assert not bad, bad


def test_checks_do_not_break_transformations():
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = jc.random_gamma(0, lat, 1e-3)
    u = jnp.zeros((lat.num_vertices, 2))
    phi = jnp.zeros(lat.num_cells)
    f = jax.jit(lambda p: jc.energy(lat, u, phi, p, gamma, prm))
    assert np.isfinite(float(f(1.0)))
    assert np.isfinite(float(jax.grad(lambda p: jc.energy(lat, u, phi, p, gamma, prm))(1.0)))
    m = jax.vmap(lambda p: jc.margins(lat, u, p, gamma))(jnp.array([1.0, 1.001]))
    assert m.shape == (2, lat.num_cells) and m.dtype == jnp.float64
    d = jax.grad(lambda K: jc.sensitivity.onset_pressure(K, 1e3, 1e-3))(1e4)
    assert np.isfinite(float(d))
    assert jax.jit(jc.analytic.onset_pressure)(1e4, 1e3, 1e-3).dtype == jnp.float64
    assert json.dumps(float(jax.jit(jc.c_of_L, static_argnums=0)(lat, gamma, 1e-3)[0]))


SETUP_CODE = r"""
import json
import jax
from jax._src import xla_bridge
before = bool(xla_bridge._CPU_ENABLE_ASYNC_DISPATCH.value)
from jaxcrack.cli import setup_process
setup_process()
import jax.numpy as jnp
import jaxcrack as jc
from jaxcrack import newton
lat = jc.TriangularLattice(4, 4)
g = jnp.ones(2 * lat.num_free_vertices)
k = jnp.tile(jnp.eye(6), (lat.num_cells, 1, 1))
x = jax.jit(lambda k, g: newton.sparse_solve(lat, k, g, 1e-10))(k, g)
print(json.dumps({"before": before, "x64": bool(jax.config.read("jax_enable_x64")),
                  "async": bool(xla_bridge._CPU_ENABLE_ASYNC_DISPATCH.value),
                  "finite": bool(jnp.all(jnp.isfinite(x)))}))
"""


def test_processes_jaxcrack_owns_run_float64_without_cpu_async_dispatch():
    """The CLI's set-up (also the sweep workers' and the reproduction scripts',
    jaxcrack._checks.setup_process) turns x64 on and CPU async dispatch off before the first
    computation (host callbacks: docs/benchmarks.md, "Host callbacks and CPU async
    dispatch"), and the host SuperLU solve then runs under jit."""
    out = subprocess.run(
        [sys.executable, "-c", SETUP_CODE], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout.strip().splitlines()[-1])
    assert rep == {"before": True, "x64": True, "async": False, "finite": True}

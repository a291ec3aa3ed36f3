"""What a late state is made of, and what a late relaxation moves (issue 11's late-stage cost).

For relaxed states (checkpoints of a run directory), a census of the cells by region of g
(``b tr U < -1`` compressed past the band, ``|b tr U| <= 1`` in it, ``> 1`` expanded past it,
where the elastic energy and its stiffness vanish), wet and dry. Then, for the cells of
nonzero stiffness (``b tr U <= 1``), their clusters through shared edges
(:func:`jaxcrack.drawing.edge_clusters`): a cluster without a cell on the fixed row meets the
rest only at single vertices (hinges) or through cells past the band. So it can move rigidly
at no elastic cost until a contact cell is pushed back into the band. "Floating" vertices are
those in no cell of nonzero stiffness.

For pairs of states (``--motion A:B``; a flip and its relaxation apart when the checkpoints
are consecutive), the change ``du = u_B - u_A`` is split by the clusters of state B. For each
cluster it is the best rigid motion of its own vertices (a translation and a small rotation,
least squares, in coordinates unwrapped along the cluster's own edges; a cluster that wraps
round the periodic direction gets the two translations only) plus the rest (its
deformation). Vertices that lie in several clusters or in none are counted apart. Each
part is reported as a share of ``sum |du|^2``.

    python scripts/late_bodies.py RUNDIR --census 5985 6000 --motion 5909:5910 5931:5933 \\
        --out late_bodies.json

A checkpoint is named by its event count (``RUNDIR/checkpoints/ckpt-<n>.npz``) or given as a
path to an ``.npz`` checkpoint (for example one taken from an older commit of a run's pack).
NumPy only: nothing is compiled.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from jaxcrack.drawing import edge_clusters, volumetric_strain_np
from jaxcrack.rundir import lattice_from, params_from, read_manifest


def load_state(run: Path, ref: str) -> tuple[int, np.ndarray, np.ndarray]:
    """``(n_events, u (N, 2), phi (M,))`` of a checkpoint named by event count or path."""
    f = Path(ref) if ref.endswith(".npz") else run / "checkpoints" / f"ckpt-{int(ref):09d}.npz"
    if not f.exists():
        raise SystemExit(f"no checkpoint {f}")
    with np.load(f) as d:
        return int(d["n_events"]), np.asarray(d["u"]), np.asarray(d["phi"])


def census(lattice, b: float, u, phi) -> dict:
    """Counts of a relaxed state (see the module docstring)."""
    s = b * volumetric_strain_np(lattice, u)
    dry = np.asarray(phi) > 0.5
    past, comp = s > 1.0, s < -1.0
    band = ~past & ~comp
    stiff = ~past
    label, anchored = edge_clusters(lattice, stiff)
    held = np.zeros(lattice.num_vertices, bool)
    held[lattice.cells[stiff].ravel()] = True
    det = stiff & ~anchored
    sizes = np.bincount(label[det]) if det.any() else np.zeros(1, int)
    return dict(
        dry_fraction=float(dry.mean()),
        dry_compressed=int((dry & comp).sum()),
        dry_in_band=int((dry & band).sum()),
        dry_past_band=int((dry & past).sum()),
        wet_in_band=int((~dry & band).sum()),
        wet_past_band=int((~dry & past).sum()),
        within_1pc_below_upper_edge=int(((s > 0.99) & (s <= 1.0)).sum()),
        within_1pc_above_upper_edge=int(((s > 1.0) & (s < 1.01)).sum()),
        floating_vertices=int((~held & ~lattice.fixed_vertices).sum()),
        anchored_clusters=int(np.unique(label[anchored]).size),
        anchored_cells=int(anchored.sum()),
        detached_clusters=int(np.unique(label[det]).size),
        detached_cells=int(det.sum()),
        largest_detached_cells=int(sizes.max()),
    )


def unwrapped(lattice, cells_k) -> tuple[np.ndarray, bool]:
    """Vertex positions ``(N, 2)`` of one cluster (its cells ``cells_k (m, 3)``) with the
    periodic ``y`` unwrapped along the cluster's edges from its first vertex, and whether the
    cluster wraps round the periodic direction (then no unwrapping is consistent, and a
    rotation is not a rigid motion of it). Rows of vertices outside the cluster are unused."""
    import scipy.sparse as sp
    import scipy.sparse.csgraph as csgraph

    pos = np.array(lattice.positions, dtype=np.float64)
    width = float(lattice.ny)
    a = cells_k[:, [0, 1, 2]].ravel()
    c = cells_k[:, [1, 2, 0]].ravel()
    n = lattice.num_vertices
    graph = sp.coo_matrix((np.ones(a.size), (a, c)), shape=(n, n))
    order, pred = csgraph.breadth_first_order(graph, int(cells_k[0, 0]), directed=False)

    def image(dy):
        return (dy + width / 2) % width - width / 2

    y = pos[:, 1].copy()
    for v in order[1:]:
        y[v] = y[pred[v]] + image(pos[v, 1] - pos[pred[v], 1])
    wraps = bool(np.any(np.abs((y[c] - y[a]) - image(pos[c, 1] - pos[a, 1])) > 1e-9))
    pos[:, 1] = y
    return pos, wraps


def motion(lattice, b: float, u0, u1) -> dict:
    """Shares of ``sum |du|^2`` by the clusters of the state ``u1`` (module docstring)."""
    du = np.where(lattice.fixed_vertices[:, None], 0.0, u1 - u0)
    stiff = b * volumetric_strain_np(lattice, u1) <= 1.0
    label, anchored = edge_clusters(lattice, stiff)
    cells = lattice.cells
    owner = np.full(lattice.num_vertices, -1)
    shared = np.zeros(lattice.num_vertices, bool)
    for k in np.unique(label[stiff]):
        vv = np.unique(cells[label == k].ravel())
        shared[vv[owner[vv] >= 0]] = True
        owner[vv] = k
    owner[shared | lattice.fixed_vertices] = -1
    anchored_labels = set(np.unique(label[anchored]).tolist())
    total = float((du**2).sum())
    parts = dict.fromkeys(
        ("detached_rigid", "detached_deformation", "anchored_rigid", "anchored_deformation"), 0.0
    )
    wrapping = 0
    for k in np.unique(owner[owner >= 0]):
        vv = np.flatnonzero(owner == k)
        pos, wraps = unwrapped(lattice, cells[label == k])
        wrapping += wraps
        x = pos[vv] - pos[vv].mean(axis=0)
        A = np.zeros((2 * vv.size, 2 if wraps else 3))
        A[0::2, 0], A[1::2, 1] = 1.0, 1.0
        if not wraps:
            A[0::2, 2], A[1::2, 2] = -x[:, 1], x[:, 0]
        d = du[vv].ravel()
        coef = np.linalg.lstsq(A, d, rcond=None)[0]
        rigid = A @ coef
        kind = "anchored" if int(k) in anchored_labels else "detached"
        parts[f"{kind}_rigid"] += float(rigid @ rigid)
        parts[f"{kind}_deformation"] += float((d - rigid) @ (d - rigid))
    rest = total - sum(parts.values())
    out = {name: v / total if total > 0 else 0.0 for name, v in parts.items()}
    out["shared_or_floating_vertices"] = rest / total if total > 0 else 0.0
    out["max_abs_du"] = float(np.abs(du).max())
    out["wrapping_clusters"] = int(wrapping)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="run directory (its run.json gives lattice and b)")
    ap.add_argument("--census", nargs="*", default=[], metavar="CKPT")
    ap.add_argument("--motion", nargs="*", default=[], metavar="A:B")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    m = read_manifest(args.run)
    lat, b = lattice_from(m), float(params_from(m).b)
    rec = {"run": str(args.run), "lattice": [lat.nx, lat.ny], "b": b, "census": [], "motion": []}
    for ref in args.census:
        n, u, phi = load_state(args.run, ref)
        row = {"events": n, **census(lat, b, u, phi)}
        rec["census"].append(row)
        print(json.dumps(row), flush=True)
    for pair in args.motion:
        a, sep, c = pair.partition(":")
        if not sep:
            raise SystemExit(f"--motion takes A:B pairs, got {pair!r}")
        (na, ua, _), (nc, uc, _) = load_state(args.run, a), load_state(args.run, c)
        row = {"from_events": na, "to_events": nc, **motion(lat, b, ua, uc)}
        rec["motion"].append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        args.out.write_text(json.dumps(rec, indent=1) + "\n")
    return rec


if __name__ == "__main__":
    main()

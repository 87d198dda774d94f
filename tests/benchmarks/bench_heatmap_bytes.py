"""Bytes per point of the dashboard's heatmap JSON on a Fig. 5-size atlas: the compact form against the old one.

    python tests/benchmarks/bench_heatmap_bytes.py [--spec sweep/specs/paper_fig5_driven.toml]

The Fig. 5 spec (2 branches x 2 h x 91 c1 x 141 omega = 51,324 points) is written as a real store with
every unit committed with synthetic values (:func:`bench_http_atlas.fill`: full-precision floats, the
worst case for a text encoding; computing the real atlas takes hours). ``GET /v1/campaigns/{id}/heatmap``'s
body is :func:`sweep.service.routes_dashboard.heatmap_data` serialized as the route does; the old form
(format 1: one object per cell with its fields and full-precision numbers, serialized as FastAPI's
JSONResponse does) is rebuilt from the same data with :func:`expand_cells` and the atlas's own values.
Prints one JSON object: bytes per point of each, raw and gzip-compressed (the route compresses when the
client accepts gzip; every browser does), and the ratios old / new. Also checks that the compact form
expands to the old one (same cells, same colours, numbers to 7 significant digits). Sizes only, no
timings: the figures do not depend on the machine's load.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import sys
import tempfile
import tomllib
from pathlib import Path

sys.path.insert(0, os.fspath(Path(__file__).resolve().parents[2]))
sys.path.insert(0, os.fspath(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_http_atlas import fill  # noqa: E402


def old_form(data: dict, ds) -> bytes:
    """Format 1 of the heatmap: per panel a list of cells, each with every field and full-precision numbers."""
    from sweep.service.routes_dashboard import expand_cells

    panels = []
    for p, cells in zip(data["panels"], expand_cells(data)):
        sl = ds.sel(branch=p["branch"], gamma=p["gamma"], h=p["h"]).transpose("c1", "omega")
        for cell in cells:
            for name in ("max_re_lambda", "leading_imag", "power"):
                v = float(sl[name].values[cell["i"], cell["j"]])
                cell[name] = v if np.isfinite(v) else None
        panels.append({k: p[k] for k in ("branch", "gamma", "h", "label", "omega", "c1", "existence")}
                      | {"cells": cells})
    body = {k: data[k] for k in ("tol", "halfrange", "scale", "has_verdict", "greys")}
    body.update(panels=panels, points_drawn=data["points_drawn"])
    return json.dumps(body, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default=os.fspath(Path(__file__).resolve().parents[2] / "sweep/specs/"
                                                "paper_fig5_driven.toml"))
    args = ap.parse_args()
    from sweep import open_atlas
    from sweep.service.routes_dashboard import _heatmap_body, expand_cells

    spec = tomllib.loads(Path(args.spec).read_text())
    spec["run"].pop("store", None)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "atlas.zarr")
        points = fill(spec, path)
        new = _heatmap_body(Path(path), None)
        data = json.loads(new)
        ds = open_atlas(path).load()
        old = old_form(data, ds)
        # the compact form carries the old one: same cells, same colours, numbers to 7 significant digits
        ref = json.loads(old)
        for cells, p in zip(expand_cells(data), ref["panels"]):
            assert len(cells) == len(p["cells"])
            for a, b in zip(cells, p["cells"]):
                assert a["colour"] == b["colour"] and a["status"] == b["status"] and a["marks"] == b["marks"]
                for name in ("max_re_lambda", "leading_imag", "power"):
                    assert (a[name] is None) == (b[name] is None)
                    if a[name] is not None:
                        assert abs(a[name] - b[name]) <= 5e-7 * abs(b[name]), (name, a[name], b[name])
    n = data["points_drawn"]
    assert n == points
    out = {"points": n, "old_bytes_per_point": len(old) / n, "new_bytes_per_point": len(new) / n,
           "old_gzip_bytes_per_point": len(gzip.compress(old, 6)) / n,
           "new_gzip_bytes_per_point": len(gzip.compress(new, 6)) / n,
           "old_mb": len(old) / 1e6, "new_mb": len(new) / 1e6}
    out["ratio_old_over_new"] = out["old_bytes_per_point"] / out["new_bytes_per_point"]
    out["ratio_old_over_new_gzip"] = out["old_bytes_per_point"] / out["new_gzip_bytes_per_point"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()

"""Two sweeps of the same seeds, compared pair by pair: mean ρ of each, the paired difference
(B − A, ± the 95 % half-width 1.96·sd/√n), and the floor breaches, geofence exits and overflights
of each, per (method, density).

    python bench/sweep_diff.py A/results.csv B/results.csv [--names A B]

Both files are what ``asfm sweep`` / ``bench/bench_sweep.py`` write; only the (method, density,
seed) rows present in both are compared. Prints a Markdown table; a file without the
``overflights`` column (written before it existed) shows "–" there.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import defaultdict


def read(path: str) -> dict[tuple[str, float, int], dict]:
    with open(path, newline="") as f:
        return {(r["method"], float(r["density"]), int(r["seed"])): r for r in csv.DictReader(f)}


def _total(rows: list[dict], key: str) -> int | None:
    """Σ of an integer column, None when the file has no such column."""
    if any(key not in r or r[key] in ("", None) for r in rows):
        return None
    return sum(int(r[key]) for r in rows)


def compare(a: dict, b: dict) -> list[dict]:
    cells: dict[tuple[str, float], list[tuple[dict, dict]]] = defaultdict(list)
    for key in sorted(set(a) & set(b)):
        cells[key[:2]].append((a[key], b[key]))
    rows = []
    for (method, dens), pairs in cells.items():
        pa = [float(x["performance"]) for x, _ in pairs]
        pb = [float(y["performance"]) for _, y in pairs]
        d = [y - x for x, y in zip(pa, pb, strict=True)]
        n = len(d)
        mean_d = sum(d) / n
        sd = math.sqrt(sum((v - mean_d) ** 2 for v in d) / (n - 1)) if n > 1 else float("nan")
        rows.append({
            "method": method, "density": dens, "n": n,
            "rho_a": sum(pa) / n, "rho_b": sum(pb) / n, "diff": mean_d, "half": 1.96 * sd / math.sqrt(n),
            "breaches_a": sum(int(x["floor_breaches"]) for x, _ in pairs),
            "breaches_b": sum(int(y["floor_breaches"]) for _, y in pairs),
            "exits_a": sum(int(x["geofence_exits"]) for x, _ in pairs),
            "exits_b": sum(int(y["geofence_exits"]) for _, y in pairs),
            "overflights_a": _total([x for x, _ in pairs], "overflights"),
            "overflights_b": _total([y for _, y in pairs], "overflights"),
        })
    return rows


def _show(n: int | None) -> str:
    return "–" if n is None else str(n)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--names", nargs=2, default=("A", "B"))
    args = ap.parse_args(argv)
    try:
        rows = compare(read(args.a), read(args.b))
    except (OSError, KeyError, ValueError) as exc:
        print(f"sweep_diff: {exc}", file=sys.stderr)
        return 2
    if not rows:
        print("sweep_diff: no (method, density, seed) in both files", file=sys.stderr)
        return 2
    na, nb = args.names
    print(f"| method | density /m² | n | ρ {na} | ρ {nb} | {nb} − {na} (paired, 95 %) | "
          f"breaches {na} → {nb} | exits {na} → {nb} | overflights {na} → {nb} |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['density']:.2f} | {r['n']} | {r['rho_a']:.3f} | {r['rho_b']:.3f} | "
              f"{r['diff']:+.3f} ± {r['half']:.3f} | {r['breaches_a']} → {r['breaches_b']} | "
              f"{r['exits_a']} → {r['exits_b']} | "
              f"{_show(r['overflights_a'])} → {_show(r['overflights_b'])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

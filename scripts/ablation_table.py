"""Markdown table of the ablation (docs/ablation.md) from runs/ablation/*.test.json, the JSON that
`vismvs-train --evaluate ... --json` writes: per variant the last stage on all held-out views
(per-image means, as the official val.py), then pooled over the pixels every source sees and
over those some source cannot see, and the occlusion AUROC of the pair uncertainty S.
usage: python scripts/ablation_table.py runs/ablation > runs/ablation/table.md"""
import json
import pathlib
import sys

ORDER = ["variance", "average", "max_pool", "visibility", "single_stage"]
# The paper's Table 2 (BlendedMVS validation, share of pixels under 1 interval, %).
PAPER = {"variance": "79.31", "average": "83.03", "max_pool": "84.71", "visibility": "85.35 / 90.86"}


def cells(st):
    if st is None:
        return ["-", "-", "-"]
    return [f"{st['l1']:.2f}", f"{100 * st['less1']:.1f}", f"{100 * st['less3']:.1f}"]


def main():
    root = pathlib.Path(sys.argv[1])
    results = {p.name[: -len(".test.json")]: json.loads(p.read_text()) for p in root.glob("*.test.json")}
    def key(name):
        base, _, seed = name.partition("_seed")
        return (ORDER.index(base) if base in ORDER else len(ORDER), base, seed)
    head = ("| variant | L1 (Δ) | < 1 Δ % | < 3 Δ % | visible: L1 | < 1 % | < 3 % "
            "| occluded: L1 | < 1 % | < 3 % | AUROC of S | paper < 1 Δ % |")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for name in sorted(results, key=key):
        v = results[name]
        base, _, seed = name.partition("_seed")
        label = base if not seed else f"{base} (seed {seed})"
        # Only visibility fusion trains S (the uncertainty loss); elsewhere it is untrained.
        trained_s = base in ("visibility", "single_stage")
        auroc = f"{v['auroc']:.3f}" if trained_s and v.get("auroc") is not None else "-"
        row = [label] + cells(v["stages"][-1]) + cells(v.get("visible")) + cells(v.get("occluded"))
        row += [auroc, PAPER.get(base, "-") if not seed else ""]
        print("| " + " | ".join(row) + " |")
    n = {v["images"] for v in results.values()}
    print(f"\n{', '.join(map(str, sorted(n)))} held-out reference views, 4 sources each.")


if __name__ == "__main__":
    main()

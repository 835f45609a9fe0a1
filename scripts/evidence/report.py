#!/usr/bin/env python3
"""Writes the camera-displacement benchmark's EVIDENCE.md and its plot from the eval JSONs of
scripts/evidence/run.sh (OUT/eval/GEN/VARIANT/seedS/posK.json, `viewbank-train eval --json`).

    .venv/bin/python scripts/evidence/report.py --root OUT --evidence docs/EVIDENCE.md \\
        --img docs/img/evidence.png --command "bash scripts/evidence/run.sh" --wall-s 5123 \\
        --settings OUT/settings.json [--smoke]

Numbers are the original views' (the camera the policy is evaluated from); success is the
fraction of held-out scenes whose final chunk target lies within the success radius of the
grasp point with the gripper closed. Mean ± spread over seeds: spread is the sample standard
deviation (0 with one seed). The plot is drawn with Pillow (no matplotlib dependency).
The reading section is left as a TODO for a human: this script never claims an ordering.
"""
import argparse
import glob
import json
import os
import platform
import statistics
import subprocess

from PIL import Image, ImageDraw, ImageFont

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def load(root):
    """{(gen, variant): {seed: {pos: report}}} from OUT/eval."""
    runs = {}
    for path in sorted(glob.glob(os.path.join(root, "eval", "*", "*", "seed*", "pos*.json"))):
        seed_dir, pos = os.path.split(path)
        var_dir, seed = os.path.split(seed_dir)
        gen_dir, variant = os.path.split(var_dir)
        gen = os.path.basename(gen_dir)
        with open(path) as f:
            rep = json.load(f)
        k = int(pos[3:-5])
        runs.setdefault((gen, variant), {}).setdefault(int(seed[4:]), {})[k] = rep
    return runs


def mean_spread(xs):
    m = statistics.fmean(xs)
    return m, (statistics.stdev(xs) if len(xs) > 1 else 0.0)


def summarize(runs, positions):
    """Rows {gen, variant, seeds, pos: {k: {success, translation_cm, rotation_deg}}}."""
    rows = []
    for (gen, variant), seeds in runs.items():
        row = {"generator": gen, "variant": variant, "seeds": sorted(seeds), "pos": {}}
        for k in positions:
            reps = [seeds[s][k]["original"] for s in sorted(seeds) if k in seeds[s]]
            if not reps:
                continue
            row["pos"][k] = {
                "success": mean_spread([r["success_rate"] for r in reps]),
                "translation_cm": mean_spread([r["final_translation_cm"] for r in reps]),
                # Reports written before eval had a median fall back to the mean.
                "median_cm": mean_spread([r.get("final_translation_cm_median",
                                                r["final_translation_cm"]) for r in reps]),
                "rotation_deg": mean_spread([r["final_rotation_deg"] for r in reps]),
                # The eval bank's synthesized view of each scene (one perturbation within the
                # training bounds): how the policy does on the kind of image it trained on.
                "synth_median_cm": mean_spread([
                    seeds[s][k]["synthesized"].get("final_translation_cm_median",
                                                   seeds[s][k]["synthesized"]
                                                   ["final_translation_cm"])
                    for s in sorted(seeds) if k in seeds[s]]),
                "chunks": reps[0]["chunks"],
            }
            diags = [seeds[s][k]["diagnose"] for s in sorted(seeds)
                     if k in seeds[s] and seeds[s][k].get("diagnose")]
            if diags:
                row["pos"][k]["diagnose"] = {
                    "r_xyz": mean_spread([statistics.fmean(d["correlation"][:3]) for d in diags]),
                    "probe_time": diags[0]["probes"][0]["time"],
                    "probe_cm": mean_spread([d["probes"][0]["estimate_cm"] for d in diags]),
                    "mean_predictor_cm": mean_spread([d["mean_predictor_cm"] for d in diags]),
                    "spread_ratio": mean_spread([d["sample_spread_cm"] / d["target_spread_cm"]
                                                 for d in diags if d["target_spread_cm"] > 0]
                                                or [float("nan")]),
                }
        rows.append(row)
    order = {"ddpm": 0, "flow": 1}
    variants = ["robot-frame", "oc-vla", "oc-vla+synth", "oc-vla+equiv", "oc-vla++",
                "oc-vla++@points", "oc-vla++@oracle", "oc-vla++@fill-holes",
                "oc-vla++@hole-augment", "oc-vla++@wide-bounds"]
    rows.sort(key=lambda r: (order.get(r["generator"], 9),
                             variants.index(r["variant"]) if r["variant"] in variants else 9))
    return rows


def targets(rows, positions):
    """The issue #26 targets as arithmetic on the success table (means over seeds; "spread" is
    the larger of the two rows' sample standard deviations, 0 for one seed)."""
    L = ["## The issue's targets, checked\n",
         "Arithmetic on the success table above (percentage points, means over seeds). "
         "\"By more than the spread\": the difference of the means exceeds the larger of the two "
         "rows' sample standard deviations over seeds (a one-seed row has none).\n"]
    for gen in sorted({r["generator"] for r in rows}):
        by = {r["variant"]: r for r in rows if r["generator"] == gen}
        succ = {v: {k: tuple(100 * x for x in r["pos"][k]["success"]) for k in positions}
                for v, r in by.items()}
        rf, base = succ.get("robot-frame"), succ.get("oc-vla")
        if rf:
            m = rf[0][0]
            L.append(f"- {gen} robot-frame at position 0: {m:.0f} % "
                     f"({'meets' if m >= 60 else 'does NOT meet'} >= 60 %)")
        if not base:
            continue
        for v in succ:
            if v in ("robot-frame", "oc-vla"):
                continue
            d = succ[v][0][0] - base[0][0]
            L.append(f"- {gen} {v} at position 0: {succ[v][0][0]:.0f} % vs oc-vla "
                     f"{base[0][0]:.0f} % = {d:+.0f} points "
                     f"({'within' if abs(d) <= 5 else 'NOT within'} 5)")
        pairs = [("oc-vla", "robot-frame")] + [(v, "oc-vla") for v in succ
                                               if v.startswith("oc-vla++")]
        for k in (2, 3):
            if k not in positions:
                continue
            for a, b in pairs:
                if a in succ and b in succ:
                    (ma, sa), (mb, sb) = succ[a][k], succ[b][k]
                    d, sp = ma - mb, max(sa, sb)
                    verdict = ("beats it by more than the spread" if d > sp
                               else "does NOT beat it by more than the spread")
                    L.append(f"- {gen} position {k}: {a} {ma:.0f} % vs {b} {mb:.0f} %: "
                             f"{d:+.0f} points, spread {sp:.0f} ({verdict})")
        if "oc-vla++" in succ and "oc-vla++@oracle" in succ:
            gaps = ", ".join(f"{succ['oc-vla++@oracle'][k][0] - succ['oc-vla++'][k][0]:+.0f}"
                             for k in positions)
            L.append(f"- {gen} oracle views minus mesh views (oc-vla++), positions "
                     f"{positions[0]}-{positions[-1]}: {gaps} points")
    L.append("")
    return L


def plot(rows, offsets, path, title, key="success", scale=100.0, y_max=100.0, y_step=20,
         y_label="success %"):
    """`key` (success, in %, by default) vs camera displacement (cm), one line per variant, with
    ±spread bars; flow rows dashed."""
    w, h, ml, mr, mt, mb = 900, 560, 70, 230, 40, 60
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    x_max = max(o[0] for o in offsets) * 1.05 or 1.0
    px = lambda x: ml + (w - ml - mr) * x / x_max  # noqa: E731
    py = lambda y: h - mb - (h - mt - mb) * min(y, y_max) / y_max  # noqa: E731
    d.rectangle([ml, mt, w - mr, h - mb], outline="black")
    for y in range(0, int(y_max) + 1, y_step):
        d.line([ml, py(y), w - mr, py(y)], fill=(225, 225, 225))
        d.text((ml - 30, py(y) - 6), f"{y}", fill="black", font=font)
    for k, (cm, deg) in enumerate(offsets):
        d.line([px(cm), h - mb, px(cm), h - mb + 5], fill="black")
        d.text((px(cm) - 25, h - mb + 8), f"pos {k}: {cm:.1f} cm", fill="black", font=font)
        d.text((px(cm) - 25, h - mb + 20), f"{deg:.1f} deg", fill="black", font=font)
    d.text((ml, 12), title, fill="black", font=font)
    d.text((ml + 180, h - 18), "camera displacement from position 0", fill="black", font=font)
    d.text((6, mt - 20), y_label, fill="black", font=font)
    for i, row in enumerate(rows):
        col = COLOURS[i % len(COLOURS)]
        pts = [(px(offsets[k][0]), py(scale * row["pos"][k][key][0]), row["pos"][k])
               for k in sorted(row["pos"])]
        dash = row["generator"] == "flow"
        for (x0, y0, _), (x1, y1, _) in zip(pts, pts[1:]):
            if dash:
                n = 12
                for j in range(0, n, 2):
                    a, b = j / n, (j + 1) / n
                    d.line([x0 + (x1 - x0) * a, y0 + (y1 - y0) * a,
                            x0 + (x1 - x0) * b, y0 + (y1 - y0) * b], fill=col, width=2)
            else:
                d.line([x0, y0, x1, y1], fill=col, width=2)
        for x, y, p in pts:
            s = scale * p[key][1]
            d.line([x, y - (py(0) - py(s)), x, y + (py(0) - py(s))], fill=col)
            d.ellipse([x - 3, y - 3, x + 3, y + 3], fill=col)
        ly = mt + 10 + 18 * i
        d.line([w - mr + 15, ly + 6, w - mr + 40, ly + 6], fill=col, width=2)
        d.text((w - mr + 46, ly), f"{row['variant']} ({row['generator']}, {len(row['seeds'])} seeds)",
               fill="black", font=font)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    img.save(path)


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def fmt(ms, pct=False, digits=1):
    m, s = ms
    return f"{100 * m:.0f} ± {100 * s:.0f}" if pct else f"{m:.{digits}f} ± {s:.{digits}f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--evidence", required=True)
    ap.add_argument("--img", required=True)
    ap.add_argument("--command", required=True)
    ap.add_argument("--wall-s", type=float, required=True)
    ap.add_argument("--settings", required=True)
    ap.add_argument("--smoke", action="store_true")
    a = ap.parse_args()
    with open(a.settings) as f:
        settings = json.load(f)
    with open(os.path.join(a.root, "data", "data.json")) as f:
        data = json.load(f)
    offsets = [(p["offset_cm"], p["offset_deg"]) for p in data["positions"]]
    positions = list(range(len(offsets)))
    runs = load(a.root)
    if not runs:
        raise SystemExit(f"no eval reports under {a.root}/eval")
    rows = summarize(runs, positions)
    missing = [(r["generator"], r["variant"], k) for r in rows for k in positions
               if k not in r["pos"]]
    if missing:
        raise SystemExit(f"missing evaluations: {missing}")
    label = "SMOKE RUN (tiny sizes; the numbers mean nothing)" if a.smoke else "full run"
    plot(rows, offsets, a.img, f"Success vs camera displacement ({label})")
    img_median = os.path.splitext(a.img)[0] + "-median.png"
    plot(rows, offsets, img_median,
         f"Median final-target error vs camera displacement ({label})", key="median_cm",
         scale=1.0, y_max=20.0, y_step=5, y_label="median error, cm (lower is better)")
    radius = next(iter(next(iter(runs.values())).values()))[0]["success_radius_cm"]
    img_rel = os.path.relpath(os.path.abspath(a.img), os.path.dirname(os.path.abspath(a.evidence)))
    L = []
    L.append("# Evidence: camera-displacement benchmark\n")
    if a.smoke:
        L.append("> **SMOKE RUN.** Produced by `run.sh --smoke` with tiny sizes and a few training "
                 "steps to check the pipeline end to end. These numbers are not evidence of "
                 "anything.\n")
    L.append(f"Produced by `{a.command}` (commit {git_commit()}): trained from camera position 0 "
             "only, evaluated open-loop on held-out scenes seen from the paper's four calibrated "
             "camera positions, each with its true calibration.\n")
    L.append("## Setup\n")
    s = settings
    L.append(f"- Task: {data['train_scenes']} training scenes (position 0), {data['eval_scenes']} "
             f"held-out scenes per position; the target is always the red block among 3-4 "
             f"blocks; T = {data['chunk']}; rendered {data['width']}x{data['height']} "
             f"(`scripts/evidence/make_data.py`, seed {data['seed']}).")
    L.append(f"- Training bank: `viewbank generate --resize {s['resize']} --views {s['views']}` "
             f"(perturbations ≤ {s['max_translation_m']} m, ≤ {s['max_rotation_deg']}°); eval "
             f"banks: `--views 1 --min-coverage 0` of each position's dataset.")
    L.append(f"- Policy: the reference policy with `--pool {s['pool']}`; {s['steps']} steps, "
             f"batch {s['batch']}, peak lr {s['lr']}, seeds {s['seeds']}; every variant of a "
             "generator uses the same seeds, so initialization, batches and noise are identical "
             "within a comparison; camera-frame variants get the state in the camera frame "
             "(`--state-frame auto`).")
    L.append(f"- Success: final chunk target within {radius} cm of the grasp point and gripper "
             "command < 0.5 (closed). Translation / rotation: error of the final chunk target. "
             "Original views only. Mean ± sample standard deviation over seeds.")
    L.append(f"- Machine: {os.cpu_count()} CPUs (`nproc`), {cpu_model()}; wall time "
             f"{a.wall_s / 60:.1f} min for the whole command.\n")
    L.append("Camera positions (offset from position 0): " + "; ".join(
        f"{k}: {cm:.1f} cm / {deg:.1f}°" for k, (cm, deg) in enumerate(offsets)) + ".\n")
    if s.get("wide_bounds"):
        L.append(f"- Bounds row (`oc-vla++@wide-bounds`): oc-vla++ trained on a bank whose "
                 f"perturbations reach {s['wide_bounds']} (covering the evaluation offsets), "
                 "everything else as the `oc-vla++` row.\n")
    if s.get("holes"):
        L.append("- Hole rows (issue #26): `oc-vla++@fill-holes` trains on a bank made with "
                 "`--fill-holes push-pull` (the holes filled from the seen pixels, the masks "
                 "unchanged); `oc-vla++@hole-augment` trains on the plain bank with "
                 "`viewbank-train --hole-augment` (" + s["holes"].split("; ")[-1] + ": real hole "
                 "shapes put on that fraction of the original views); everything else as the "
                 "`oc-vla++` row.\n")
    if s.get("renderers"):
        L.append("- Renderer rows (issue #26): `oc-vla++@points` trains on a bank drawn by the point "
                 "splat (`--render points`, same frames, seed and bounds); `oc-vla++@oracle` on "
                 "the oracle bank: the mesh bank's frames and sampled poses (`cam_k_from_robot`), "
                 "each view rendered exactly by the scene's own ray caster at the dataset's size "
                 "and resized as the originals are (`scripts/evidence/oracle.py`, then `viewbank "
                 "replace-views`; `viewbank verify` accepts it) - no holes, no cracks, no black "
                 "borders; everything else as the `oc-vla++` row.\n")
    if s.get("jobs"):
        L.append(f"- Budget: {s['jobs']} runs at a time, {s['threads']} thread(s) each.\n")
    L.append("## Success rate (%)\n")
    head = "| generator | variant | seeds | " + " | ".join(f"pos {k}" for k in positions) + " |"
    L.append(head)
    L.append("|" + "---|" * (3 + len(positions)))
    for r in rows:
        L.append(f"| {r['generator']} | {r['variant']} | {len(r['seeds'])} | " + " | ".join(
            fmt(r["pos"][k]["success"], pct=True) for k in positions) + " |")
    L.append("")
    for key, name in (("translation_cm", "Final-target translation error, mean (cm)"),
                      ("median_cm", "Final-target translation error, median (cm)"),
                      ("rotation_deg", "Final-target rotation error (degrees)"),
                      ("synth_median_cm", "Synthesized views: final-target translation error, "
                       "median (cm)")):
        L.append(f"## {name}\n")
        if key == "synth_median_cm":
            L.append("Not the benchmark: each eval scene's view synthesized by the eval bank "
                     "(`--views 1`: one perturbation within the training bounds of that "
                     "position's image, holes black), i.e. the kind of image the paired variants "
                     "train on.\n")
        L.append(head)
        L.append("|" + "---|" * (3 + len(positions)))
        for r in rows:
            L.append(f"| {r['generator']} | {r['variant']} | {len(r['seeds'])} | " + " | ".join(
                fmt(r["pos"][k][key]) for k in positions) + " |")
        L.append("")
    L.append(f"![success vs camera displacement]({img_rel})\n")
    median_rel = os.path.splitext(img_rel)[0] + "-median.png"
    L.append(f"![median final-target error vs camera displacement]({median_rel})\n")
    diag_pos = [k for k in (0, positions[-1]) if any("diagnose" in r["pos"][k] for r in rows)]
    if diag_pos:
        L.append("## Is the policy using the image? (`eval --diagnose`)\n")
        L.append("Per position: r = Pearson correlation of the sampled and expert final x, y, z "
                 "(mean of the three); the clean estimate from pure noise at the first probe "
                 "time vs predicting the mean target (both cm); sample spread / target spread "
                 "of the final positions. Mean over seeds.\n")
        L.append("| generator | variant | " + " | ".join(
            f"pos {k}: r | pos {k}: estimate / mean (cm) | pos {k}: spread ratio"
            for k in diag_pos) + " |")
        L.append("|" + "---|" * (2 + 3 * len(diag_pos)))
        for r in rows:
            cells = []
            for k in diag_pos:
                d = r["pos"][k].get("diagnose")
                if not d:
                    cells += ["–"] * 3
                    continue
                cells += [f"{d['r_xyz'][0]:.2f}",
                          f"{d['probe_cm'][0]:.1f} / {d['mean_predictor_cm'][0]:.1f} "
                          f"({d['probe_time']})",
                          f"{d['spread_ratio'][0]:.2f}"]
            L.append(f"| {r['generator']} | {r['variant']} | " + " | ".join(cells) + " |")
        L.append("")
    L.extend(targets(rows, positions))
    L.append("For comparison, the paper's table (success from position 0 to 3): Dita base "
             "61.7 → 31.7 %, OC-VLA 68.3 → 40.8 %, OC-VLA++ 68.3 → 48.3 %.\n")
    L.append("## Reading\n")
    L.append("**TODO (human):** write this from the numbers above: which of the paper's "
             "orderings reproduce here (equal success at position 0; OC-VLA degrading more "
             "gracefully than robot-frame; OC-VLA++ more gracefully still) and which do not, "
             "given the spread over seeds. This section is deliberately not generated.\n")
    L.append("## Raw results\n")
    L.append(f"Every eval JSON is under `{a.root}/eval/GEN/VARIANT/seedS/posK.json`; "
             f"training logs under `{a.root}/runs/`.\n")
    os.makedirs(os.path.dirname(os.path.abspath(a.evidence)), exist_ok=True)
    with open(a.evidence, "w") as f:
        f.write("\n".join(L))
    print(f"wrote {a.evidence} and {a.img}")


if __name__ == "__main__":
    main()

"""EVALUATION.md and its picture grids from one `meshup-nb bench paper` result.

Every sentence with a number is generated from the result, so a rerun on another model rewrites
the verdicts too (agreement or disagreement with the paper is decided by the numbers, not by hand).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from meshup_nb.bench.paper import (
    PAPER_R_PRECISION,
    PAPER_R_PRECISION_TEXTDEFORMER,
    PAPER_WEIGHT_GUESSING,
)
from meshup_nb.export import preview_strip
from meshup_nb.fileio import atomic_path, atomic_write_text
from meshup_nb.render import RenderConfig

CELL = 96  # pixels per rendered view
# albedo of the vertices inside each localised concept's 3D mask (by concept index), the rest grey
MASK_COLOURS = ((0.95, 0.55, 0.15), (0.2, 0.5, 0.95))
GREY = RenderConfig.grey  # the renderer's untextured albedo: outside the masks, as a global result
VIEWS = 2  # views per cell: front and back
LABEL_H, ROW_LABEL_W = 14, 150


def mask_colours(masks: dict, n: int) -> np.ndarray | None:
    """(n,3) albedo: grey, and each localised concept's mask (concept index -> (n,) bool) in its
    MASK_COLOURS entry; None for a result with no mask (rendered plain grey)."""
    if not masks:
        return None
    colours = np.full((n, 3), GREY)
    for ci, mask in sorted(masks.items()):
        colours[np.asarray(mask, dtype=bool)] = MASK_COLOURS[ci % len(MASK_COLOURS)]
    return colours


def picture_grid(rows) -> Image.Image:
    """rows : [(row label, [(cell caption, result with .V (N,3) and .faces (F,3)), ...]), ...] ->
    one image, a row of ring renders per result row, captions above the cells. A result's albedo:
    its .colors (N,3) where it has them, else its .masks (mask_colours)."""
    cols = max(len(cells) for _, cells in rows)
    w = ROW_LABEL_W + cols * VIEWS * CELL
    h = len(rows) * (CELL + LABEL_H)
    img = Image.new("RGB", (w, h), "white")
    draw = ImageDraw.Draw(img)
    for r, (label, cells) in enumerate(rows):
        y = r * (CELL + LABEL_H)
        draw.text((4, y + LABEL_H + CELL // 2 - 6), label, fill="black")
        for c, (caption, res) in enumerate(cells):
            x = ROW_LABEL_W + c * VIEWS * CELL
            strip = preview_strip(np.asarray(res.V, dtype=np.float32), res.faces, n_views=VIEWS, resolution=CELL,
                                  colors=(res.colors if getattr(res, "colors", None) is not None
                                          else mask_colours(res.masks, len(res.V))))
            img.paste(Image.fromarray(strip), (x, y + LABEL_H))
            draw.text((x + 3, y + 1), caption, fill="black")
    return img


def _fmt(v) -> str:
    return "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def _table(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows] + [""]


def _r_precision(r: dict, settings: dict) -> list[str]:
    rp = r["r_precision"]
    sources = [k for k in rp if isinstance(rp[k], dict) and "per_word" in rp[k]]
    lines = ["## R-precision (Table 3)", "",
             f"Each source is deformed towards one word at a time; each result is classified from "
             f"{settings['classifier']['renders_per_result']} renders by the held-out classifier over the "
             f"{len(rp['vocabulary'])}-word vocabulary ({', '.join(rp['vocabulary'])}).", ""]
    lines += _table(["", "ours: R@1 (held-out shape classifier)", "paper: MeshUp, CLIP R-precision",
                     "paper: TextDeformer"],
                    [[f"overall ({rp['n']} results)", rp["overall"],
                      " / ".join(f"{v} ({k})" for k, v in PAPER_R_PRECISION.items()),
                      " / ".join(f"{v}" for v in PAPER_R_PRECISION_TEXTDEFORMER.values())]]
                    + [[f"from {s}", rp[s]["r_at_1"], "", ""] for s in sources])
    for s in sources:
        lines += _table([f"word (from {s})", "right", "predicted", "p(word)"],
                        [[w, rp[s]["per_word"][w], rp[s]["predicted"][w], rp[s]["p_own"][w]] for w in rp[s]["per_word"]])
    missed = [f"{w} (from {s}, read as {rp[s]['predicted'][w]})" for s in sources for w, ok in rp[s]["per_word"].items()
              if not ok]
    verdict = ("at or above" if rp["overall"] >= max(PAPER_R_PRECISION.values()) else
               "within" if rp["overall"] >= min(PAPER_R_PRECISION.values()) else "below")
    lines += [f"Overall R@1 is {rp['overall']} (issue target 0.9), {verdict} the paper's 0.8-0.9 for MeshUp. "
              + (f"Missed: {', '.join(missed)}. " if missed else "Every word was read right. ")
              + "The classifier is not CLIP and the vocabulary is the shape world's, so the comparison is "
              "of kind, not of value.", "", "![R-precision results](paper_r_precision.png)", ""]
    return lines


def _weight_guessing(r: dict) -> list[str]:
    wg = r["weight_guessing"]
    lines = ["## Weight guessing (Table 2)", "",
             f"Pairs {', '.join('/'.join(p) for p in wg['pairs'])}, seeds {wg['seeds']}: the four blends of a pair "
             f"and seed are ranked by {wg['score']}; a result is right when its rank is its weight's.", ""]
    rows = []
    for key, v in wg["per_weight"].items():
        wa = float(key.split("/")[0])
        rows.append([f"A {key.split('/')[0]} / B {key.split('/')[1]}", v, PAPER_WEIGHT_GUESSING.get(wa)])
    rows.append(["overall", wg["overall"], round(float(np.mean(list(PAPER_WEIGHT_GUESSING.values()))), 3)])
    lines += _table(["weights", "ours: rank right (classifier)", "paper: users right (cat / hippo)"], rows)
    lines += _table(["pair", "rank right", "scores p(A)/(p(A)+p(B)) by seed, w_A " +
                     " / ".join(str(w[0]) for w in wg["weights"])],
                    [[k, v, "; ".join(str(s) for s in wg["scores"][k])] for k, v in wg["per_pair"].items()])
    lo, hi = min(PAPER_WEIGHT_GUESSING.values()), max(PAPER_WEIGHT_GUESSING.values())
    verdict = ("above" if wg["overall"] > hi else "within" if wg["overall"] >= lo else "below")
    lowest = {k: min(min(seed) for seed in v) for k, v in wg["scores"].items()}
    leaning = [k for k, v in lowest.items() if v > 0.5]
    lean = (f" Every blend of {', '.join(leaning)} scores above 0.5 (lowest "
            f"{', '.join(str(lowest[k]) for k in leaning)}): the first word shows at every weight, even at w_A 0.2, so the "
            "order of the weights can be read from the results but not their values." if leaning else "")
    lines += [f"Overall {wg['overall']} of the results rank where their weights do (issue target 0.9), {verdict} "
              f"the range of the paper's users ({lo}-{hi}).{lean}", "", "![weight guessing](paper_weight_guessing.png)", ""]
    return lines


def _interpolation(r: dict) -> list[str]:
    ib = r["interpolation_baseline"]
    a, b = ib["pair"]
    rows = [[w, ib["bsd"]["p_a"][i], ib["bsd"]["p_b"][i], ib["interpolation"]["p_a"][i], ib["interpolation"]["p_b"][i]]
            for i, w in enumerate(ib["w_a"])]
    lines = ["## Shape interpolation baseline (supplement)", ""]
    lines += _table(["w_" + a, f"BSD p({a})", f"BSD p({b})", f"interpolation p({a})", f"interpolation p({b})"], rows)
    m = ib["target_mass"]
    agree = "agreeing with" if ib["bsd_beats_interpolation"] else "disagreeing with"
    lines += [f"Scalar: `{ib['scalar']}` = {ib['definition']}. BSD {m['bsd']}, vertex interpolation "
              f"{m['interpolation']}: BSD {'beats' if ib['bsd_beats_interpolation'] else 'does not beat'} "
              f"interpolation, {agree} the paper's claim that interpolation lets no new target features emerge "
              "(the paper shows it in a figure only, with no number).", "",
              "![interpolation baseline](paper_interpolation_baseline.png)", ""]
    return lines


def _modified_cfg(r: dict) -> list[str]:
    mc = r["modified_cfg"]
    lines = ["## Modified CFG ablation (supplement)", "",
             f"Self-blending of \"{mc['word']}\" from the icosphere"
             + (f", regulariser weight {mc['reg_weight']}" if mc["reg_weight"] is not None else "")
             + ": mean vertex displacement (normalised space, longest side 1) by weight.", ""]
    lines += _table(["weight"] + [f"{w:.0%}" for w in mc["weights"]] + ["Spearman"],
                    [[f"{mode} CFG"] + mc[mode]["displacement"] + [mc[mode]["spearman"]] for mode in ("standard", "modified")]
                    + [[f"{mode}: p({mc['word']})"] + mc[mode]["p_word"] + [""] for mode in ("standard", "modified")])
    sm, ss = mc["modified"]["spearman"], mc["standard"]["spearman"]
    met = sm is not None and sm >= 0.95 and (ss is None or sm > ss)
    small = [i for i, w in enumerate(mc["weights"]) if 0 < w <= 0.15]

    def small_mean(mode):
        return float(np.mean([mc[mode]["displacement"][i] for i in small])) if small else None

    lines += [f"Spearman of displacement with weight: modified {_fmt(sm)}, standard {_fmt(ss)} (issue target: "
              f"modified >= 0.95 and above standard: {'met' if met else 'not met'}). At weights up to 15% the "
              f"standard CFG moves the mesh {_fmt(small_mean('standard'))} on average, the modified "
              f"{_fmt(small_mean('modified'))}"
              + (f"; at weight 0 the standard CFG still moves it {_fmt(mc['standard']['displacement'][0])} (the null "
                 f"prompt's bias), the modified {_fmt(mc['modified']['displacement'][0])}" if mc["weights"][0] == 0 else "")
              + "; "
              "the paper reports (in a figure) irregular, biased results at these weights without the modified "
              f"CFG and a smooth rise with it{'' if met else ', which this run does not reproduce'}.", "",
              "![modified CFG](paper_modified_cfg.png)", ""]
    return lines


def _roi(r: dict) -> list[str]:
    ra, lo = r["roi_ablation"], r["localisation"]
    lines = ["## 3D ROI ablation (supplement)", "",
             f"Two localised targets ({lo['control']['two']}); the cross-attention masks come from the 3D map "
             "V_R rasterised per view, or from each view's own thresholded 2D map. Leakage: mean displacement "
             "outside the 3D masks over that inside (outside's mean offset removed); mask fraction: share of "
             "vertices inside; mean dihedral angle: the mean angle between the normals of neighbouring faces, "
             f"which creases and spikes raise (the source icosphere: {ra['source_dihedral_deg']} degrees).", ""]
    lines += _table(["masks", "leakage", "mask fraction", "mean dihedral angle (degrees)"],
                    [[k, ra[k]["leakage"], ra[k]["mask_fraction"], ra[k]["dihedral_deg"]] for k in ("2d", "3d")])
    l2, l3 = ra["2d"]["leakage"], ra["3d"]["leakage"]
    d2, d3 = ra["2d"]["dihedral_deg"], ra["3d"]["dihedral_deg"]
    better = l3 is not None and l2 is not None and l3 < l2
    # a difference under 2% of the source's own angle is the tessellation's, not a crease
    tie = 0.02 * ra["source_dihedral_deg"]
    smoothness = ("unknown" if d3 is None or d2 is None else "smoother" if d3 < d2 - tie else
                  "rougher" if d3 > d2 + tie else "as smooth as the 2D maps' (within 2% of the source's angle)")
    smoother = smoothness == "smoother"
    lines += [f"Leakage {l3} with the 3D map against {l2} with per-view 2D maps: the 3D map "
              f"{'confines' if better else 'does not confine'} the edit better here. Mean dihedral angle {d3} "
              f"against {d2} degrees: the 3D map's surface is {smoothness}. The paper "
              "shows (in a figure, no number) sharp artifacts and lost detail with 2D maps"
              + ("." if better and smoother else "; this run reproduces neither." if not (better or smoother)
                 else "; this run reproduces one of the two."),
              "", "![3D ROI ablation](paper_roi_ablation.png)", "",
              "## Localised control", "", f"Proximity prior on: geodesic falloff sigma {lo['proximity']}; off: 0 "
              f"(the paper's). Single target: {lo['control']['single']}, with the final masked solve.", ""]
    rows = []
    for kind in ("single", "two"):
        for name, m in lo[kind].items():
            rows.append([kind, name.replace("_", " "), m["leakage"], m["leakage_before_masked_solve"], m["mask_fraction"],
                         m.get("control_in_mask", "")])
    lines += _table(["targets", "prior", "leakage", "leakage before the masked solve", "mask fraction", "control in mask"], rows)
    two = lo["two"]
    lines += [f"Two targets: leakage {two['with_proximity']['leakage']} with the prior, {two['without_proximity']['leakage']} "
              "without. The paper's method holds nothing between two localised regions (only a single target gets the final "
              "masked solve), so the band between the caps moves with them; leakage near or above 1 says the result "
              "changed about as much there as inside the masks. A single target's final solve holds the faces outside "
              "the mask at the source, so its leakage is small by construction; the leakage before that solve and the "
              "mask fraction show what the ROI alone does. The paper "
              "shows localisation in figures only.", "", "![localisation](paper_localisation.png)", ""]
    return lines


def write_report(result: dict, figures: dict, folder: Path) -> dict:
    """Write folder/EVALUATION.md and folder/paper_*.png; returns {name: path}."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, rows in figures.items():
        path = folder / f"paper_{name}.png"
        with atomic_path(path) as tmp:
            picture_grid(rows).save(tmp, format="PNG")
        paths[name] = path
    s = result["settings"]
    head = ["# Evaluation: the paper's evidence on this project's model", "",
            f"Generated by `meshup-nb bench paper --report {folder}` in {result['seconds']} s"
            + (f" ({s['counts']['cached_runs']} of the {s['counts']['runs']} deformations read back from an earlier "
               f"run's cache; they took {s['deformation_s']} s in all when they ran)" if s["counts"]["cached_runs"]
               else f" (the deformations: {s['deformation_s']} s)")
            + f". Model `{s['model']}`" + (f" (bundled weights `{s['bundled']}`)" if s.get("bundled") else "") + " "
            f"on {s['device']} in {s['dtype']}; {s['iterations']} iterations a run, "
            f"{s['views']} views x {s['grad_accum']} per step, "
            f"guidance {s['guidance_scale']}; sources: an icosphere of {s['source_faces']} faces and a shape-world "
            f"{s['second_source']}; {s['counts']['runs']} deformations. Results are classified by a shape classifier "
            f"that guided and tuned nothing: trained here on renders of the reference shapes (seed "
            f"{s['classifier']['seed']}, data seed {s['classifier']['data_seed']}), accuracy {s['classifier']['accuracy']} "
            "on fresh renders. Pictures: two views a result (front, back); in a localised result the vertices "
            "inside the first concept's 3D mask are orange, the second's blue.", ""]
    if s["quick"]:
        head += ["**Smoke settings (`--quick`): a few steps a run. These numbers say nothing about the method.**", ""]
    body = _r_precision(result, s) + _weight_guessing(result) + _interpolation(result) + _modified_cfg(result) + _roi(result)
    tail = ["## Settings", "", "```json", json.dumps(s, indent=2), "```", ""]
    md = folder / "EVALUATION.md"
    atomic_write_text(md, "\n".join(head + body + tail))
    paths["report"] = md
    return paths

"""The command line's grammar: one subcommand per job, each naming the function that runs it."""
from __future__ import annotations

import argparse

from meshup_nb.cli.bench import cmd_bench
from meshup_nb.cli.deform import cmd_deform
from meshup_nb.cli.demo import cmd_demo
from meshup_nb.cli.field import FIELD_DEGREE, FIELD_GRID
from meshup_nb.cli.keyframes import MAX_KEYFRAMES, cmd_keyframes

DESCRIPTION = "The `meshup-nb` command: demo, deform, keyframes, bench."


def attach_negative_control(argv: list[str]) -> list[str]:
    """``--control -1:FILE`` as ``--control=-1:FILE`` (and ``--weight-map -1=FILE`` likewise):
    argparse takes a value starting with '-' and not a plain number for an option and stops with
    "expected one argument", where the index deserves parse_control's message naming the valid range."""
    out, k = [], 0
    while k < len(argv):
        if (argv[k] in ("--control", "--weight-map") and k + 1 < len(argv) and argv[k + 1][:1] == "-"
                and argv[k + 1][1:2].isdigit()):
            out.append(f"{argv[k]}={argv[k + 1]}")
            k += 2
        else:
            out.append(argv[k])
            k += 1
    return out


class _ConceptAction(argparse.Action):
    """--concept / --image-concept / --mesh-concept append (kind, value) to one list, so the
    concepts keep the command line's order (weights and --control indices follow it)."""

    def __call__(self, parser, namespace, values, option_string=None):
        items = list(getattr(namespace, self.dest, None) or [])
        items.append((self.const, values))
        setattr(namespace, self.dest, items)


def _add_concepts(p: argparse.ArgumentParser, text: str, image: str, mesh: str) -> None:
    p.add_argument("--concept", dest="concepts", action=_ConceptAction, const="text", default=[], help=text)
    p.add_argument("--image-concept", dest="concepts", action=_ConceptAction, const="image",
                   metavar="NAME=DIR_OR_FILES", help=image)
    p.add_argument("--mesh-concept", dest="concepts", action=_ConceptAction, const="mesh", metavar="NAME=MESH",
                   help=mesh)
    p.add_argument("--learn-steps", type=int, default=None,
                   help="steps of textual inversion / LoRA iterations for learned concepts (default: the model's)")


def _add_model(p: argparse.ArgumentParser) -> None:
    from meshup_nb.registry import DTYPES  # it loads torch: when a parser is built, not when meshup_nb.cli is imported

    p.add_argument("--model", default="tiny",
                   help="tiny | tiny-v1 | if | sd | a model id or diffusers folder (default: tiny)")
    p.add_argument("--device", default="auto", help="auto (CUDA, else Apple MPS, else the CPU) | cpu | cuda | cuda:N | mps")
    p.add_argument("--dtype", default="auto", choices=("auto", *DTYPES),
                   help="the model's weights: auto = float16 on a GPU, bfloat16 on CPUs that compute it natively "
                        "(AVX512-BF16/AMX), else float32")
    p.add_argument("--seed", type=int, default=0)


def _add_settings(p: argparse.ArgumentParser, set_help: str) -> None:
    p.add_argument("--iters", type=int, default=None, help="iterations (default: the model's)")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", help=set_help)


def _add_deform(sub) -> None:
    p = sub.add_parser("deform", help="deform a mesh towards weighted concepts")
    p.add_argument("source", help="mesh file (obj, ply, off, stl, glb, gltf) or icosphere[:LEVEL]")
    _add_concepts(p, "a target prompt; repeat for a blend",
                  "an image target: textual inversion of the images in DIR (or FILE,FILE,...); learned once and "
                  "cached in --out/concepts",
                  "a mesh target: DreamBooth-LoRA on renders of MESH; cached in --out/concepts")
    p.add_argument("--source-lora", default=None, metavar="FILE|fit",
                   help="localise with the self-attention of a LoRA fitted to the source: a saved adapter "
                        "file, or 'fit' to fit one (cached in --out/concepts)")
    p.add_argument("--weights", type=float, nargs="+",
                   help="one weight per concept, >= 0, sum <= 1 (with --weight-map, the weights of the concepts "
                        "without a map; a mapped concept's entry is replaced by its map)")
    p.add_argument("--control", action="append", default=[], metavar="CONCEPT_INDEX:FILE",
                   help="localise a concept (0-based, in command-line order) to the 0-based vertex ids in "
                        "FILE (txt, json or npy)")
    p.add_argument("--control-numbering", choices=("file", "geometry"), default="file",
                   help="vertex numbering of --control files that do not state one: 'file' (the mesh "
                        "file's own order of OBJ v lines / PLY vertices, as Blender and MeshLab number "
                        "it; default) or 'geometry' "
                        "(meshup_nb's welded vertices). Files saved by the notebook picker state theirs")
    p.add_argument("--weight-map", action="append", default=[], metavar="CONCEPT_INDEX=FILE[:ATTRIBUTE]",
                   help="paint a concept's weight (0-based, in command-line order) per vertex, in [0, 1]: an .npy "
                        "of one value per vertex (the mesh file's own vertex order, or meshup_nb's welded one), "
                        "or a PLY vertex attribute (e.g. 1=painted.ply:weight_cone; MeshLab's 'quality' too) or "
                        "a map saved by the notebook (.npz:NAME). Concepts without a map keep their --weights "
                        "value everywhere; every vertex's weights must sum to at most 1")
    p.add_argument("--normalize-maps", action="store_true",
                   help="scale the weights of each vertex where they sum above 1 down to sum 1, instead of "
                        "refusing the maps")
    _add_model(p)
    _add_settings(p, "any DeformConfig setting by its dotted path, e.g. views=16, guidance.guidance_scale=20, "
                     "guidance.max_batch=4, roi.threshold=0.7, camera.elevation=[0,30]")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--resume", action="store_true", help="continue the run checkpointed in --out")
    p.add_argument("--overwrite", action="store_true", help="replace what --out holds")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_deform)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="the main job on the bundled model: a single concept and a blend")
    p.add_argument("--out", default="meshup_demo")
    p.add_argument("--quick", action="store_true", help="a few steps only (smoke test)")
    _add_model(p)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_demo)


def _add_keyframes(sub) -> None:
    p = sub.add_parser("keyframes", help="run a grid of keyframes over the blend simplex and export it")
    p.add_argument("source", help="mesh file or icosphere[:LEVEL]")
    _add_concepts(p, "a concept prompt; two or more concepts in all",
                  "an image concept (textual inversion), cached in --out/concepts",
                  "a mesh concept (DreamBooth-LoRA on its renders), cached in --out/concepts")
    p.add_argument("--grid", type=int, default=None,
                   help="divisions per simplex edge (2: corners + midpoints); a grid G over n concepts means "
                        f"C(G+n-1, n-1) keyframes (2 concepts: G+1; 3 concepts: (G+1)(G+2)/2), at most {MAX_KEYFRAMES}; "
                        f"with --field, the GLB's morph targets sampled from the field (default: 2, --field: {FIELD_GRID})")
    p.add_argument("--field", action="store_true",
                   help="train ONE blend field J(w) over the whole simplex instead of a run per keyframe, then export "
                        "it with its samples: the field file, GLB morph targets on the --grid, a GIF along a closed "
                        "path (resumable: --resume)")
    p.add_argument("--degree", type=int, default=None,
                   help=f"--field: the field's polynomial degree in w (default {FIELD_DEGREE}; same as --set field.degree=D)")
    p.add_argument("--weights", type=float, nargs="+",
                   help="--field: the field's default weights (one per concept, on its simplex: >= 0, sum 1), recorded "
                        "in the field file and metrics (default: equal shares)")
    p.add_argument("--control", action="append", default=[], metavar="CONCEPT_INDEX:FILE",
                   help="--field: localise a concept to the vertex ids in FILE (as deform --control)")
    p.add_argument("--control-numbering", choices=("file", "geometry"), default="file",
                   help="--field: vertex numbering of --control files that do not state one (see deform --help)")
    _add_model(p)
    _add_settings(p, "any DeformConfig setting by its dotted path (see deform --help)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per keyframe worker (--field: of the one run)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://host:8786) to spread keyframes")
    p.add_argument("--mp4", action="store_true", help="also write an MP4 of the blend path")
    p.add_argument("--out", required=True)
    p.add_argument("--resume", action="store_true",
                   help="--field: continue the field run checkpointed in --out (a keyframe grid resumes on any rerun)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    # a --field run is built as deform's (cli.deform), without its source-LoRA and painted-map inputs
    p.set_defaults(func=cmd_keyframes, source_lora=None, weight_map=[], normalize_maps=False)


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its figures")
    p.add_argument("name", help="solver | render | sds | tiny-model | deform | concepts | keyframes | ui | fullsize | "
                                "gpu | paper | blendfield")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.add_argument("--quick", action="store_true", help="smaller sizes, for smoke tests")
    p.add_argument("--only", default=None, metavar="SECTION,...",
                   help="deform only: run these sections (single, blend, local, resume, step_breakdown, demo, "
                        "scaling, painted)")
    p.add_argument("--model", default=None,
                   help="paper, blendfield, deform, tiny-model: tiny | tiny-v1 | if | sd | a model id, diffusers folder or "
                        "folder of exported bundled weights (default: tiny)")
    p.add_argument("--report", default=None, metavar="DIR",
                   help="paper: write DIR/EVALUATION.md and its pictures; blendfield: DIR/BLENDFIELD.md; "
                        "deform --only painted: DIR/PAINTED.md")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="paper, blendfield: processes running the independent deformations, one thread each "
                        "(default: one per CPU core, up to 8, for a bundled model on the CPU; 1 otherwise)")
    p.set_defaults(func=cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meshup-nb", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_deform, _add_demo, _add_keyframes, _add_bench):
        add(sub)
    return parser

"""``meshup-nb demo``: the main job on the bundled model, a single concept and a blend."""
from __future__ import annotations

import argparse

from meshup_nb.cli.options import load_model, precision
from meshup_nb.cli.output import output_folder, prepare_output
from meshup_nb.fileio import OWNER_MARK


def cmd_demo(args: argparse.Namespace) -> int:
    from meshup_nb.deform import DeformConfig, Deformer
    from meshup_nb.mesh import icosphere

    out = output_folder(args.out)
    # the demo's own earlier output is replaced; anything else in the folder is protected
    prepare_output(out, overwrite=args.overwrite or (out / OWNER_MARK).is_file(), resume=False)
    level, iters = (2, 6) if args.quick else (3, 200)
    source = icosphere(level)
    runs = [("single", ["a cube"], [1.0]), ("blend", ["a cube", "a cone"], [0.5, 0.5])]
    summary = []
    denoiser, device, _ = load_model(args)
    print(precision(denoiser, args.dtype))
    for name, concepts, weights in runs:
        deformer = Deformer(source, concepts, weights, config=DeformConfig(iterations=iters, seed=args.seed),
                            denoiser=denoiser, checkpoint=out / name / "checkpoint.pt", device=device)
        print(f"{deformer} on model {deformer.denoiser.name}")
        deformer.run(progress=not args.no_progress)
        paths = deformer.export(out / name)
        summary.append((name, concepts, weights, paths))
    print("\nmeshup-nb demo: results")
    for name, concepts, weights, paths in summary:
        blend = " + ".join(f"{w:g} x {c!r}" for c, w in zip(concepts, weights))
        print(f"  {name}: {blend}")
        for what, path in paths.items():
            print(f"    {what:>15}: {path}")
    return 0

"""``dscrl export``: write a trained pair as ONNX (or ``torch.export``) files for a robot (:mod:`dscrl.deploy.export`)."""

from __future__ import annotations

import argparse
import json


def export_parser() -> argparse.ArgumentParser:
    from dscrl.deploy.export import FORMATS, shipped_names

    names = ", ".join(shipped_names()) or "none shipped yet"
    parser = argparse.ArgumentParser(
        prog="dscrl export",
        description="Export a trained planning + control pair for a robot: planner (obstacle mask, its SDF, "
        "extent -> the map's tensors, once per map; those and the start -> the deterministic plan) and "
        "controller (observation, subgoal and the run's extra inputs -> the mean action), with deploy.json "
        "naming every input and output with its shape, dtype and unit. dscrl.deploy.PolicyRuntime runs the "
        "folder on a robot.")
    parser.add_argument("source", help=f"a run folder of `dscrl train` (its checkpoint.pt), a checkpoint file, or "
                        f"the name of shipped weights ({names})")
    parser.add_argument("--format", choices=FORMATS, default="onnx",
                        help="onnx: planner_map.onnx, planner.onnx and controller.onnx (needs onnx and onnxscript: "
                        "pip install 'dscrl[deploy]'); torch: the same as .pt2 files of torch.export (default: onnx)")
    parser.add_argument("--out", default="exported", help="output folder (default: exported)")
    parser.add_argument("--verbose", action="store_true", help="show the exporter's progress and warnings")
    return parser


def export_main(argv=None) -> dict:
    """Entry point of ``dscrl export``; returns the ``deploy.json`` dictionary it wrote."""
    args = export_parser().parse_args(argv)
    from dscrl.deploy.export import export_pair

    try:
        meta = export_pair(args.source, args.out, args.format, verbose=args.verbose)
    except (FileNotFoundError, ValueError, ImportError) as problem:
        raise SystemExit(f"dscrl export: {problem}") from None
    summary = {part: {"file": f"{args.out}/{meta[part]['file']}",
                      "inputs": {spec["name"]: spec["shape"] for spec in meta[part]["inputs"]}}
               for part in ("planner", "controller")}
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out}/deploy.json")
    return meta


if __name__ == "__main__":
    export_main()

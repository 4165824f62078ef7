"""``btf synth``: a synthetic capture with its ground truth."""

from __future__ import annotations

from .. import params
from ..util import Progress, info


def cmd_synth(args) -> int:
    from ..synth.generate import SynthOptions
    from ..workflow import synth
    with Progress("sample BTF") as bar:
        res = synth(args.material, args.output, params.from_namespace(SynthOptions, args), preview=args.preview,
                    progress=bar, log=info)
    print(f"wrote {args.output} in {res.seconds:.1f} s")
    return 0


def add_parsers(sub) -> None:
    """Add this module's commands to an argparse subparsers object."""
    s = sub.add_parser("synth", help="make a synthetic capture: sample BTF, four scans, ColorChecker, truth",
                       description="Generate the ground truth of a procedural material: the measured patch as "
                                   "a Bonn DFMF file, four flatbed scans of the whole sample turned 90 degrees "
                                   "clockwise between scans, a ColorChecker grey row, and truth.json.")
    s.add_argument("material", help="leather, wallpaper, wood, cloth or fibre")
    s.add_argument("-o", "--output", required=True, help="output folder")
    from ..synth.generate import SynthOptions
    params.add_arguments(s, SynthOptions)
    s.add_argument("--preview", action="store_true", help="also write preview.png, a contact sheet")
    s.set_defaults(func=cmd_synth)

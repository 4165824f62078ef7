"""``btf extrapolate``: the BTF of the whole sample."""

from __future__ import annotations

import sys

from .. import params
from ..util import Progress, detail


def cmd_extrapolate(args) -> int:
    from .. import workflow
    where = params.from_namespace(params.ClusterOptions, args)
    where.validate()
    with Progress("extrapolating (auto)" if args.auto else "extrapolating") as bar:
        res = workflow.extrapolate(args.btf, args.scans, args.output,
                                   params.from_namespace(params.ExtrapolationParams, args),
                                   auto=args.auto, format=args.format, progress=bar, scheduler=where.scheduler,
                                   workers=where.workers, log=detail)
    r, p, paths = res.data["record"], res.data["params"], res.outputs
    sw, sh = res.data["sample_size"]
    (w, h), s = r["target"]["size_texels"], r["search"]
    print(f"wrote {paths['btf']}: {w} x {h} texels from a {sw} x {sh} sample "
          f"(R = {p.R}, ws = {p.ws:g}, wc = {p.wc:g}, {p.descriptor}; "
          f"{res.figures['search_s']:.1f} s + {res.figures['write_s']:.1f} s writing)")
    m = r["matching_lights"]
    print(f"  BTF lights {m['lights']} at theta {m['light_theta_deg']}, phi {m['light_phi_deg']} deg; "
          f"colour factors {', '.join(f'{v:.3f}' for v in r['colour_factors'])}")
    print(f"  search: {s['method']} ({', '.join(f'{k} {v}' for k, v in s.items() if k != 'method')}); "
          f"{r['distinct_sample_texels_used']} distinct sample texels used; distance median "
          f"{r['distance']['median']:.3f}, p95 {r['distance']['p95']:.3f}")
    for line in res.lines:
        if line.startswith("tileable:"):
            print("  " + line)
        elif line.startswith("warning: a repeat"):
            print(f"btf extrapolate: {line}", file=sys.stderr)
    if p.blend is not None:
        print(f"  blend: the {p.blend} nearest combined (bandwidth {p.blend_bandwidth:g}); the output holds "
              "materialised eigentextures, the index map the nearest of each")
        sh = r.get("blend", {}).get("sharpen")
        if sh:
            print(f"  blend sharpen: fine detail times {sh['gain']:g} ({sh['chosen_by']})")
    if args.auto:
        a = r["auto"]
        loc = a["location"]
        if a.get("fallback"):
            print(f"  auto: sample not found in the scans ({loc['reason']}); the paper's method with the parameters "
                  "given")
        else:
            c = a["chosen"]
            cal = r["calibration"]
            print(f"  auto: sample found at ({loc['matrix'][0][2]:.2f}, {loc['matrix'][1][2]:.2f}), turned "
                  f"{loc['rotation_deg']:.2f} deg, NCC {loc['score']:.3f}; calibration: blur "
                  f"{cal['blur']['sigma_texels']:g} texels, colour model {cal['colour']['model']} (held-out RMSE "
                  f"{cal['colour']['residuals']['models'][cal['colour']['model']]['held_out_rmse']:.4f}, paper's "
                  f"ratio {cal['colour']['residuals']['models']['paper']['held_out_rmse']:.4f}), descriptors "
                  f"{cal['descriptors'][c['descriptor']]['model']}")
            print(f"  auto: chosen ws = {c['ws']:g}, wc = {c['wc']:g}, R = {c['R']}, descriptor {c['descriptor']}"
                  + (f", blend bandwidth {c['blend_bandwidth']:g}" if "blend_bandwidth" in c else "")
                  + f"; held-out score (log RMSE) {a['held_out_log_rmse']:.4f} (the paper's defaults "
                  f"{a['paper_defaults_held_out_log_rmse']:.4f}) over {a['queries']} overlap texels, exclusion "
                  f"{a['exclusion_texels']} texels")
            ap = a.get("appearance")
            if ap and "scores_by_weight" in ap:
                sc = ap["scores_by_weight"]
                print(f"  auto: appearance weight {ap['weight']:g} ({ap['chosen_by']}); held-out log RMSE and copy "
                      "contrast by weight: " + ", ".join(
                          f"{k}: {v['log_rmse']:.4f}" + (f" / {v['copy_contrast']:.3f}" if "copy_contrast" in v else "")
                          for k, v in sc.items()))
            elif ap:
                print(f"  auto: appearance term not learned ({ap.get('skipped')})")
        print(f"  auto: {', '.join(f'{k} {v:.1f} s' for k, v in a['timing_s'].items())}")
    print(f"  index map {paths['index']}, distance {paths['distance']}, record {paths['record']}")
    print(f"  to look at: {paths['index_view']} (the source's column and row as red and green), {paths['distance_view']}")
    return 0


def add_parsers(sub) -> None:
    """Add this module's commands to an argparse subparsers object."""
    s = sub.add_parser("extrapolate", help="extrapolate a sample BTF to the whole sample seen by the scans",
                       description="Make the BTF of the whole sample: for every texel of the prepared scans, copy "
                                   "the sample texel whose constraint vector (surface descriptors and colours under "
                                   "four lights, over a (2R+1)^2 window) is nearest. Writes the BTF, its index map "
                                   "(<stem>_index.png: R = sample column, G = sample row, 16-bit), the match "
                                   "distance (<stem>_distance.exr), a record (<stem>.json) and two pictures to "
                                   "look at (<stem>_index_view.png, <stem>_distance.png).")
    s.add_argument("--btf", required=True, help="the sample BTF")
    s.add_argument("--scans", required=True, help="a scan set folder written by btf prepare")
    params.add_arguments(s, params.ExtrapolationParams)
    s.add_argument("--auto", action="store_true",
                   help="beyond the paper: find the sample in the scans, calibrate colours, resolution and "
                        "descriptors on the overlap, and choose ws, wc, R and the descriptor by held-out retrieval "
                        "there (overrides --ws, --wc, -R, --descriptor); falls back to the paper's method, with the "
                        "values given, when the sample is not in the scans")
    s.add_argument("--format", choices=("dfmf", "fmf", "native"), default=None,
                   help="output container (default: native for .btfn, else the sample's layout)")
    s.add_argument("-o", "--output", required=True, help="output BTF file")
    params.add_arguments(s, params.ClusterOptions)
    s.set_defaults(func=cmd_extrapolate)

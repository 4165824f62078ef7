"""``btf fit FULL.btf -o TEXTURE_DIR``: the Principled texture set of a BTF."""

from __future__ import annotations


from .. import params


def add_parsers(sub):
    """Add the ``fit`` subcommand to an argparse subparsers object ``sub``."""
    s = sub.add_parser(
        "fit", help="fit a Principled BSDF per texel and write a texture set for Blender",
        description="Fit Blender's Principled BSDF (base colour, tangent-space normal, roughness, Specular IOR "
                    "Level, optionally sheen) to every texel's ABRDF over a seeded subset of the BTF's (light, view) "
                    "pairs, in log space, with a forward model calibrated against Cycles. Integrates the normals "
                    "to a height map (mm) and derives an ambient-occlusion map. For an extrapolated BTF only the "
                    "sample texels its index map uses are fitted. Writes <name>_basecolor/_normal/_roughness/"
                    "_specular/_ao (16-bit PNG or EXR), <name>_height.exr, optionally <name>_sheen, the fit-error map "
                    "<name>_fiterror.exr (and _fiterror_view.png), a contact sheet <name>_contactsheet.png and "
                    "<name>_textureset.json (names Node Wrangler matches); --preset gltf, unreal or unity writes the "
                    "maps as that target expects them instead (8-bit, packed ORM or HDRP mask map, its names and "
                    "normal convention; docs/fit.md).")
    s.add_argument("file", help="the BTF (Bonn .btf or native .btfn)")
    s.add_argument("-o", "--output", required=True, metavar="TEXTURE_DIR", help="folder for the texture set")
    s.add_argument("--name", default=None, help="texture set name (default: the BTF's file stem)")
    params.add_arguments(s, params.TextureSetOptions)
    params.add_arguments(s, params.FitOptions)
    s.set_defaults(func=cmd_fit)


def cmd_fit(args) -> int:
    from ..util import Progress, info
    from ..workflow import fit
    opts = params.from_namespace(params.FitOptions, args)
    textures = params.from_namespace(params.TextureSetOptions, args)
    textures.validate()  # before the fit
    with Progress("fit") as bar:
        res = fit(args.file, args.output, args.name, options=opts, textures=textures, progress=bar, log=info)
    f = res.figures
    print(f"{res.outputs['textureset']}: {f['size_texels']} texels ({f['texels_fitted']} fitted, "
          f"{f['per_texel_ms']:.2f} ms each), sheen {'on' if f['sheen'] else 'off'}; "
          f"held-out RMSE {f['holdout_rmse']:.4g}, log RMSE {f['holdout_log_rmse']:.4g} ({res.seconds:.1f} s)")
    return 0

"""The numpy Principled model against Cycles itself, and the texture-set names against Node Wrangler.

Tolerance. ``bench/calibrate_principled.py`` renders 21 parameter sets (roughness 0.2-0.9, Specular
IOR Level 0-1, coloured and dark bases, two tilted tangent-space normals, sheen) from 5 views under 2
light positions on both Blender versions (``btf_core/fit/principled_calibration.json``, 220 planes
each): the mean over each plane agrees with the model to 0.40 % or better without sheen (median
0.018 %; the largest differences are at grazing views, where Cycles' tabulated layering albedo and
our quadrature differ by a few tenths of a percent) and to 3.9 % with sheen (the sheen uses Zeltner
et al.'s published fits where Cycles reads its own table). This test re-renders four sets from two
views at 32 x 32 pixels and 16 samples and asserts 1 % without sheen and 5 % with it.
"""

import importlib
import sys
import tempfile
from pathlib import Path

import bpy
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import calibrate_principled as cp  # noqa: E402

PLAIN_TOL = 0.01
SHEEN_TOL = 0.05

GREY = (0.5, 0.5, 0.5)
MATERIALS = [cp.Material(GREY, 0.3, 0.5), cp.Material((0.8, 0.3, 0.1), 0.6, 1.0),
             cp.Material(GREY, 0.45, 0.25, normal=(0.3, -0.2, 0.93)),
             cp.Material((0.3, 0.1, 0.1), 0.6, 0.5, sheen_weight=1.0, sheen_roughness=0.5)]


@pytest.mark.parametrize("view", [(0.0, 0.0), (50.0, -100.0)])
def test_model_predicts_cycles(view):
    shot = cp.Shot(view_theta=view[0], view_phi=view[1], light=(0.3, -0.8, 1.6), size=32, samples=16,
                   materials=MATERIALS)
    with tempfile.TemporaryDirectory() as tmp:
        img = cp.render(shot, Path(tmp) / "calib.exr")
    rows = cp.compare(shot, img)
    assert len(rows) == len(MATERIALS)  # every plane has interior pixels
    for row in rows:
        assert row["mean_render"] > 0.01  # lit, not black
        tol = SHEEN_TOL if row["material"]["sheen_weight"] > 0 else PLAIN_TOL
        assert abs(row["rel_mean_error"]) < tol, (bpy.app.version, view, row)


def test_texture_set_names_match_node_wrangler():
    """Node Wrangler's own matcher (utils/paths.py) and default tags, as its Principled setup uses them."""
    from btf_core.fit.textureset import diagnostic_files, map_files
    addon_utils = importlib.import_module("addon_utils")
    addon_utils.enable("node_wrangler", default_set=True)
    tags = bpy.context.preferences.addons["node_wrangler"].preferences.principled_tags
    paths = importlib.import_module("node_wrangler.utils.paths")
    sockets = [["Displacement", tags.displacement.split(" "), None], ["Base Color", tags.base_color.split(" "), None],
               ["Metallic", tags.metallic.split(" "), None], ["Specular IOR Level", tags.specular.split(" "), None],
               ["Roughness", tags.rough.split(" ") + tags.gloss.split(" "), None],
               ["Bump", tags.bump.split(" "), None], ["Normal", tags.normal.split(" "), None],
               ["Transmission Weight", tags.transmission.split(" "), None],
               ["Emission Color", tags.emission.split(" "), None], ["Alpha", tags.alpha.split(" "), None],
               ["Ambient Occlusion", tags.ambient_occlusion.split(" "), None]]

    class File:
        def __init__(self, name):
            self.name = name

    files = map_files("red_wool", sheen=True)
    want = {"Displacement": files["height"], "Base Color": files["basecolor"],
            "Specular IOR Level": files["specular"], "Roughness": files["roughness"],
            "Normal": files["normal"], "Ambient Occlusion": files["ao"]}
    # the whole folder selected, diagnostics and record included: the same maps
    extra = list(diagnostic_files("red_wool").values()) + ["red_wool_textureset.json"]
    for names in (list(files.values()), list(files.values()) + extra, extra + list(files.values())):
        for s in sockets:
            s[2] = None
        paths.match_files_to_socket_names([File(f) for f in names], sockets)
        got = {s[0]: s[2] for s in sockets if s[2]}
        assert got == want, names

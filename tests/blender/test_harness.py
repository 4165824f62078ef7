import bpy

from btf_core.sampling import small_sampling


def test_bpy_and_core_share_one_numpy():
    import numpy
    assert numpy.__version__ == "1.26.4"  # the version Blender 4.2-5.0 bundle
    assert bpy.app.version >= (4, 2, 0)
    assert small_sampling(1).count > 0
    assert len(bpy.data.objects) == 0  # the fixture gave an empty file

"""Our Bonn files, read by a second independent reader: btf-extractor (Velinov's C++ btf.hh).

btf.hh reverses the rows, returns BGR, looks directions up by angles rounded to 0.1 degree,
supports colour models 0 and 11 only and clamps model 11 to [0, 1]; it crashes the process on a
file it cannot parse, so it runs in a subprocess.
"""

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from conftest import random_btf

from btf_core import BonnHeader
from btf_core.io_bonn import write_btf

ORACLE = """
import sys, numpy as np
from ubo2014_cy import Ubo2014
b = Ubo2014(sys.argv[1])
out = {}
for (tl, pl, tv, pv), (li, vi) in b.angles_vs_index_dict.items():
    out[f"{li}_{vi}"] = b.angles_to_image(tl, pl, tv, pv)[::-1, :, ::-1]  # file row order, RGB
np.savez(sys.argv[2], **out)
"""


def oracle_images(path, tmp_path):
    out = tmp_path / "oracle.npz"
    subprocess.run([sys.executable, "-c", ORACLE, str(path), str(out)], check=True, timeout=120)
    with np.load(out) as z:
        return {tuple(int(v) for v in k.split("_")): z[k] for k in z.files}


@pytest.mark.parametrize("signature,drr", [("!FMF12FCER", 1), ("!FMF12FCER", 0), ("!FMF06FCR", 0)])
def test_btf_extractor_reads_our_fmf(tmp_path, signature, drr):
    btf = replace(random_btf(layout="fmf", ks=(6,), width=7, height=5, header=BonnHeader(signature=signature)),
                  dynamic_range=drr)
    path = tmp_path / "fmf.btf"
    write_btf(btf, path)
    images = oracle_images(path, tmp_path)
    assert len(images) == btf.n_lights * btf.n_views  # every (light, view) pair found by its angles
    for (li, vi), img in images.items():
        np.testing.assert_allclose(img, btf.decode_image(li, vi), rtol=1e-5, atol=1e-6)


def test_btf_extractor_reads_our_dfmf(tmp_path):
    # Values kept inside [0, 1] because btf.hh clamps colour model 11 there.
    btf = random_btf(width=6, height=4, ks=(5, 4, 3), colour_model=11)
    f = btf.factors
    U0, S0 = f[0].U.copy(), f[0].SxV.copy()
    U0[:, 0], S0[:, 0] = 1.0, np.log(0.3)  # Y' near log(0.3): luminance about 0.3
    btf = replace(btf, factors=[replace(f[0], U=U0, SxV=S0)] + list(f[1:]))
    path = tmp_path / "dfmf.btf"
    write_btf(btf, path)
    images = oracle_images(path, tmp_path)
    assert len(images) == btf.n_lights * btf.n_views
    for (li, vi), img in images.items():
        ours = btf.decode_image(li, vi)
        assert 0.0 < ours.min() and ours.max() < 1.0
        # btf.hh computes U = U'*Y + eps where btflib has U'*(Y + eps): differences of order eps.
        np.testing.assert_allclose(img, ours, atol=5e-5)

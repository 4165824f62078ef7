import re

import numpy as np
import pytest

from btf_core import CompressedBTF, Factor
from btf_core.sampling import small_sampling


def random_btf(width=8, height=6, ks=(4, 3, 2), level=1, layout="dfmf", dtype=np.float16, seed=0,
               colour_model=11, **kwargs) -> CompressedBTF:
    """A BTF with random factors: structure-free, so every value and byte is checked by a round trip."""
    rng = np.random.default_rng(seed)
    s = small_sampling(level)
    rows = s.count ** 2
    if layout == "fmf":
        k = ks[0]
        factors = [Factor((0.1 * rng.standard_normal((rows * 3, k))).astype(dtype),
                          (0.1 * rng.standard_normal((width * height, k))).astype(dtype),
                          np.sort(rng.random(k))[::-1].astype(dtype))]
        colour_model = 0
    else:
        factors = [Factor((0.1 * rng.standard_normal((rows, k))).astype(dtype),
                          (0.1 * rng.standard_normal((width * height, k))).astype(dtype),
                          np.sort(rng.random(k))[::-1].astype(dtype)) for k in ks]
    return CompressedBTF(layout, factors, width, height, s, s, colour_model=colour_model, ppmm=10.24, **kwargs)


@pytest.fixture
def rbtf():
    return random_btf()


def make_capture(folder, material="leather", size=(160, 160), sample_size=(48, 48), **overrides):
    """A small synthetic capture (``btf synth``) plus its prepared scan set in ``folder/prepared``."""
    from btf_core.files import read
    from btf_core.prepare.pipeline import prepare_scans, write_scanset
    from btf_core.prepare.scans import load_scan
    from btf_core.synth.generate import SCAN_NAMES, SynthOptions, synthesize
    opts = dict(size=size, sample_size=sample_size, sampling="small2", k=(8,), dpi=300.0, supersample=1,
                lamp_samples=4)
    opts.update(overrides)
    synthesize(material, folder, SynthOptions(**opts), log=lambda *a: None)
    scans = [load_scan(folder / n) for n in SCAN_NAMES]
    cc, _, _ = load_scan(folder / "colorchecker.tif", 1.0)
    btf = read(folder / "sample.btf")
    ss = prepare_scans([s[0] for s in scans], [s[1] for s in scans], btf.pitch_mm, colorchecker=cc)
    write_scanset(ss, folder / "prepared")
    return folder


@pytest.fixture(scope="session")
def capture(tmp_path_factory):
    """Leather, 160 x 160 texels with a 48 x 48 sample (small2 sampling): about 6 s."""
    return make_capture(tmp_path_factory.mktemp("capture") / "leather")


from btf_core.util import PROGRESS_LINE  # noqa: E402

_PROGRESS_LINE = re.compile(PROGRESS_LINE)


def messages(stderr: str) -> list:
    """The lines of ``stderr`` that are not progress lines (``btf_core.util.Progress`` off a terminal)."""
    return [line for line in stderr.strip().splitlines() if not _PROGRESS_LINE.match(line)]

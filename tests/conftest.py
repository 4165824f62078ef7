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

"""Device primitives (bvhcl.prims): exclusive scan and the stable LSD radix sort,
checked against numpy on the sizes and key patterns that break sorts."""
import numpy as np
import pytest

from bvhcl import prims


def _scan(device, a):
    buf = device.to_device(a)
    out = device.empty(4 * len(a))
    total = prims.exclusive_scan(device, buf, len(a), out=out)
    return device.read(out, np.uint32, len(a)), total


@pytest.mark.parametrize("form", ["cpu", "workgroup"])
@pytest.mark.parametrize("n", [0, 1, 2, 127, 1023, 1024, 1025, 4095, 4096, 4097, 300_000,
                               1_100_003, 4096 * 4096 + 5])
def test_exclusive_scan(device, n, form, monkeypatch):
    """Both forms (prims._scan_chunks on CPUs, the work-group scan elsewhere), sizes
    around their block and chunk sizes and one that recurses twice."""
    if (form == "cpu") != device.is_cpu:
        monkeypatch.setattr(device, "is_cpu", form == "cpu")
    a = np.random.default_rng(n).integers(0, 50, n).astype(np.uint32)
    got, total = _scan(device, a)
    want = np.concatenate([[0], np.cumsum(a, dtype=np.uint64)[:-1]]) if n else np.zeros(0)
    assert (got == want.astype(np.uint32)).all()
    assert total == int(a.sum(dtype=np.uint64))


def test_exclusive_scan_in_place_and_device_total(device):
    a = np.ones(5000, np.uint32)
    buf = device.to_device(a)
    total = prims.exclusive_scan(device, buf, len(a), read_total=False)
    assert (device.read(buf, np.uint32, len(a)) == np.arange(5000)).all()
    assert device.read_scalar(total) == 5000


def _sort(device, keys, key_bits=None, values=None):
    n = len(keys)
    values = np.arange(n, dtype=np.uint32) if values is None else values
    kb = device.to_device(keys)
    vb = device.to_device(values)
    bits = key_bits or 8 * keys.dtype.itemsize
    ko, vo = prims.radix_sort(device, kb, vb, n, key_bits=bits, key_dtype=keys.dtype)
    return device.read(ko, keys.dtype, n), device.read(vo, np.uint32, n)


def _check_sorted(keys, got_k, got_v, key_bits):
    mask = keys.dtype.type((1 << key_bits) - 1)
    want = np.argsort(keys & mask, kind="stable")
    assert (got_v == want).all(), "values are not the stable order"
    assert (got_k == keys[want]).all(), "keys do not travel with their values"


PATTERNS = {
    "random": lambda n, rng: rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32),
    "sorted": lambda n, rng: np.sort(rng.integers(0, 2**32, n, dtype=np.uint64)).astype(np.uint32),
    "reversed": lambda n, rng: np.sort(rng.integers(0, 2**32, n, dtype=np.uint64))[::-1].astype(np.uint32),
    "all_equal": lambda n, rng: np.full(n, 0xDEADBEEF, np.uint32),
    "few_values": lambda n, rng: rng.integers(0, 3, n).astype(np.uint32) << 29,
}


@pytest.mark.parametrize("pattern", list(PATTERNS))
@pytest.mark.parametrize("n", [0, 1, 2, 3, 255, 4096, 4097, 100_003, 1_000_000])
def test_radix_sort_uint32(device, pattern, n):
    keys = PATTERNS[pattern](n, np.random.default_rng(n))
    got_k, got_v = _sort(device, keys)
    _check_sorted(keys, got_k, got_v, 32)


@pytest.mark.parametrize("n", [1, 5, 65_537, 500_000])
def test_radix_sort_uint64(device, n):
    rng = np.random.default_rng(7)
    keys = rng.integers(0, 2**63, n, dtype=np.uint64)
    keys[: n // 3] = keys[0]           # a run of duplicates: stability matters
    got_k, got_v = _sort(device, keys, key_bits=63)
    _check_sorted(keys, got_k, got_v, 63)


@pytest.mark.parametrize("key_bits", [8, 20, 30])
def test_radix_sort_low_bits_only(device, key_bits):
    """key_bits < 32 sorts by the low bits only (stably), as LBVH's 30-bit codes use it."""
    keys = np.random.default_rng(key_bits).integers(0, 2**32, 50_000, dtype=np.uint64).astype(np.uint32)
    got_k, got_v = _sort(device, keys, key_bits=key_bits)
    _check_sorted(keys, got_k, got_v, key_bits)


@pytest.mark.parametrize("key_bits", [9, 12, 20, 23, 30, 32])
def test_radix_sort_bucket_path_low_bits(device, key_bits):
    """From MSD_MIN pairs: the top-digit scatter, then each bucket's passes
    (radix_local, digits of up to 12 bits, both parities of the pass count); the bits
    above key_bits are set at random and must not count."""
    n = prims.MSD_MIN + 4097
    keys = np.random.default_rng(key_bits).integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
    got_k, got_v = _sort(device, keys, key_bits=key_bits)
    _check_sorted(keys, got_k, got_v, key_bits)


def test_radix_sort_bucket_path_63_bits(device):
    n = prims.MSD_MIN * 3
    rng = np.random.default_rng(63)
    keys = rng.integers(0, 2**64, n, dtype=np.uint64)
    keys[::7] = keys[3]                    # duplicates across the array: stability
    got_k, got_v = _sort(device, keys, key_bits=63)
    _check_sorted(keys, got_k, got_v, 63)


@pytest.mark.parametrize("share", [0.12, 0.13])
def test_radix_sort_skewed_and_tiny_buckets(device, share):
    """Eight big buckets of `share` of the pairs each (a bucket above n / MSD_SKEW sends
    the sort to the whole-array passes: 0.13 does, 0.12 does not) and the rest spread
    over the other buckets, many below radix_local's insertion-sort size, one empty."""
    n = prims.MSD_MIN * 2
    rng = np.random.default_rng(int(share * 100))
    top = rng.integers(9, 255, n)                       # bucket 255 stays empty
    big = rng.random(n) < 8 * share
    top[big] = rng.integers(1, 9, big.sum())
    keys = ((top.astype(np.uint64) << np.uint64(22)) |
            rng.integers(0, 2**22, n, dtype=np.uint64)).astype(np.uint32)
    got_k, got_v = _sort(device, keys, key_bits=30)
    _check_sorted(keys, got_k, got_v, 30)


def test_radix_sort_bucket_path_matches_whole_array_passes(device, monkeypatch):
    """Morton codes of a real mesh, both paths: the same permutation."""
    from bvhcl import geometry, scenes
    from bvhcl.device import Timer
    mesh = scenes.icosphere(7)
    geom = geometry.upload(device, mesh, Timer(), boxes=False)
    codes, _ = geometry.morton_codes(device, geom, 30, Timer())
    keys = device.read(codes, np.uint32, mesh.n_faces)
    got = _sort(device, keys, key_bits=30)
    monkeypatch.setattr(prims, "MSD_MIN", 1 << 40)
    want = _sort(device, keys, key_bits=30)
    assert (got[0] == want[0]).all() and (got[1] == want[1]).all()
    _check_sorted(keys, *got, 30)


@pytest.mark.parametrize("key_bits", [8, 12, 13, 30, 32, 63])
@pytest.mark.parametrize("n", [2, 3, 64, 65, 1000, 4097, 65_536])
def test_radix_sort_small_path_matches_whole_array_passes(device, key_bits, n, monkeypatch):
    """Up to SMALL_SORT pairs one work-item sorts them all (radix_small: insertion up to
    64, else 1-6 passes, both parities); it must give the whole-array passes' result.
    The bits above key_bits are set at random and must not count; duplicates check
    stability."""
    rng = np.random.default_rng(n + key_bits)
    dtype = np.uint64 if key_bits > 32 else np.uint32
    keys = rng.integers(0, 2**63, n, dtype=np.uint64).astype(dtype)
    keys[::5] = keys[1]
    got = _sort(device, keys, key_bits=key_bits)
    monkeypatch.setattr(prims, "SMALL_SORT", 0)
    want = _sort(device, keys, key_bits=key_bits)
    assert (got[0] == want[0]).all() and (got[1] == want[1]).all()
    _check_sorted(keys, *got, key_bits)


def test_radix_sort_carries_arbitrary_values(device):
    rng = np.random.default_rng(3)
    keys = rng.integers(0, 1000, 20_000).astype(np.uint32)
    vals = rng.integers(0, 2**32, 20_000, dtype=np.uint64).astype(np.uint32)
    got_k, got_v = _sort(device, keys, values=vals)
    order = np.argsort(keys, kind="stable")
    assert (got_v == vals[order]).all() and (got_k == keys[order]).all()


@pytest.mark.slow
def test_radix_sort_10m(device):
    keys = np.random.default_rng(10).integers(0, 2**30, 10_000_000).astype(np.uint32)
    got_k, got_v = _sort(device, keys, key_bits=30)
    _check_sorted(keys, got_k, got_v, 30)


def test_radix_sort_of_no_key_bits_keeps_the_order(device):
    keys = np.array([5, 3, 9, 1], np.uint32)
    ko, vo = prims.radix_sort(device, device.to_device(keys),
                              device.to_device(np.arange(4, dtype=np.uint32)), 4, key_bits=0)
    assert (device.read(vo, np.uint32, 4) == np.arange(4)).all()
    assert (device.read(ko, np.uint32, 4) == keys).all()

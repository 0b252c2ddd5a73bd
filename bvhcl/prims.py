"""Device primitives (kernels/prims.cl): exclusive scan and radix sort."""
from __future__ import annotations

import numpy as np

from .device import Device, Timer

SCAN_WG = 128
SCAN_BLOCK = SCAN_WG * 8
SCAN_CHUNK = 4096         # values per work-item of the CPU scan
SORT_BLOCK_MIN = 4096     # keys per radix block at least (one sequential work-item each)
SORT_BLOCKS_MAX = 256


def exclusive_scan(dev: Device, buf, n: int, out=None, timer: Timer | None = None,
                   stage: str = "scan", read_total: bool = True, total=None):
    """Exclusive prefix sum of n uint32 in `buf` into `out` (default: in place).
    Returns the total (one 4-byte read) or, with read_total=False, its device buffer:
    `total` when given (written only when n > 0), else a new zeroed one."""
    ks = dev.kernels("prims.cl")
    out = buf if out is None else out
    if total is None:
        total = dev.zeros(4)
    if n > 0:
        (_scan_chunks if dev.is_cpu else _scan)(dev, ks, buf, n, out, total, timer, stage)
    if read_total:
        return int(dev.read_scalar(total))
    return total


def _scan_chunks(dev, ks, buf, n, out, total, timer, stage):
    """CPU devices: chunk sums, their scan (the same way, recursively), chunk scans.
    The work-group scan (_scan) costs a loop over the work-group per barrier round on
    a CPU: sweep SAH spent ~120 ms of its 1.3 s on icosphere(8) in it."""
    nchunks = (n + SCAN_CHUNK - 1) // SCAN_CHUNK
    if nchunks == 1:
        dev.run(ks["scan_chunks"], 1, buf, n, SCAN_CHUNK, None, 0, out, total,
                local=1, timer=timer, stage=stage)
        return
    sums = dev.empty(4 * nchunks)
    dev.run(ks["scan_chunk_sums"], nchunks, buf, n, SCAN_CHUNK, sums, local=1,
            timer=timer, stage=stage)
    _scan_chunks(dev, ks, sums, nchunks, sums, total, timer, stage)
    dev.run(ks["scan_chunks"], nchunks, buf, n, SCAN_CHUNK, sums, 1, out, total,
            local=1, timer=timer, stage=stage)


def _scan(dev, ks, buf, n, out, total, timer, stage):
    """Other devices: work-group scans of SCAN_BLOCK values, block sums scanned the same
    way."""
    nblocks = (n + SCAN_BLOCK - 1) // SCAN_BLOCK
    if nblocks == 1:
        dev.run(ks["scan_exclusive"], SCAN_WG, buf, n, None, 0, out, total,
                local=SCAN_WG, timer=timer, stage=stage)
        return
    sums = dev.empty(4 * nblocks)
    dev.run(ks["scan_block_sums"], nblocks * SCAN_WG, buf, n, sums,
            local=SCAN_WG, timer=timer, stage=stage)
    _scan(dev, ks, sums, nblocks, sums, total, timer, stage)
    dev.run(ks["scan_exclusive"], nblocks * SCAN_WG, buf, n, sums, 1, out, total,
            local=SCAN_WG, timer=timer, stage=stage)


def sort_blocks(n: int) -> tuple[int, int]:
    """(block, nblocks): n items cut into blocks of at least SORT_BLOCK_MIN for the
    one-work-item-per-block sorts (radix_sort here, finalize.cl's height sort)."""
    nblocks = min(SORT_BLOCKS_MAX, max(1, n // SORT_BLOCK_MIN))
    block = (n + nblocks - 1) // nblocks
    return block, (n + block - 1) // block


MSD_MIN = 1 << 17        # pairs: from here radix_sort scatters by the top digit first
                         # (random 30-bit keys, wall: 70k 1.8 against 1.4 ms, 100k even,
                         # 200k 2.3 against 3.7; narrower digits for small buckets lost)
MSD_SKEW = 8             # ... unless a bucket holds more than n / MSD_SKEW pairs
LOCAL_DIGIT_BITS = 12    # kernels/prims.cl radix_local's widest digit
SMALL_SORT = 1 << 16     # pairs: up to here one work-item sorts them all (radix_small)


def radix_sort(dev: Device, keys, values, n: int, key_bits: int = 32, timer: Timer | None = None,
               stage: str = "sort", key_dtype=np.uint32):
    """Stable sort of n (key, uint32 value) pairs by the low `key_bits` bits of the
    keys. Returns (keys, values) buffers holding the result: the inputs or scratch
    buffers of the same size (ping-pong). key_dtype: np.uint32 or np.uint64.

    From MSD_MIN (128k) pairs: one pass by the top 8 bits into 256 buckets, then each
    bucket sorted by its low bits in its own work-item (kernels/prims.cl radix_local),
    where it stays in cache: the sort stage of icosphere(8)'s LBVH build 11.3-11.8 ->
    7.5-7.7 ms (alternating processes), random keys alike. A bucket of more than n / MSD_SKEW pairs would leave one core a
    large share of the work, out of cache: then (one read of the top digit's counts
    decides), below MSD_MIN and off CPUs, LSD passes of 8 bits over the whole array.
    Up to SMALL_SORT (64k) pairs on a CPU, one work-item sorts them all in cache
    (radix_small, the buckets' code): one launch instead of 3-4 per digit (1k pairs
    223 -> 73 us, 64k 1260 -> 880; at 100k the passes win)."""
    key_dtype = np.dtype(key_dtype)
    if n <= 1 or key_bits <= 0:
        return keys, values
    ks = dev.kernels("prims.cl", KEY_T="ulong" if key_dtype.itemsize == 8 else "uint")
    block, nblocks = sort_blocks(n)
    hist = dev.empty(4 * 256 * nblocks)
    k2 = dev.empty(key_dtype.itemsize * n)
    v2 = dev.empty(4 * n)
    # one pooled buffer for the passes' unused scan totals: a new one per pass would be a
    # buffer created, and released while its scan may still be queued, every pass
    total = dev.empty(16)

    def scatter(src_k, src_v, dst_k, dst_v, shift, digit_bits, check_skew=False):
        mask = (1 << digit_bits) - 1                 # bits above key_bits are ignored
        dev.run(ks["radix_histogram"], nblocks, src_k, n, shift, mask, block, nblocks, hist,
                local=1, timer=timer, stage=stage)
        if check_skew:
            counts = dev.read(hist, np.uint32, 256 * nblocks).reshape(256, nblocks)
            if int(counts.sum(axis=1).max()) > n // MSD_SKEW:
                return False
        exclusive_scan(dev, hist, 256 * nblocks, timer=timer, stage=stage, read_total=False,
                       total=total)
        dev.run(ks["radix_scatter"], nblocks, src_k, src_v, n, shift, mask, block, nblocks,
                hist, dst_k, dst_v, local=1, timer=timer, stage=stage)
        return True

    if n <= SMALL_SORT and (dev.is_cpu or dev.is_oclgrind):
        passes = -(-key_bits // LOCAL_DIGIT_BITS)
        dev.run(ks["radix_small"], 1, keys, values, k2, v2, n, key_bits,
                -(-key_bits // passes), passes, local=1, timer=timer, stage=stage)
        return (keys, values) if passes % 2 == 0 else (k2, v2)
    low = key_bits - 8
    # CPUs only (and Oclgrind, which checks it): radix_local's 16 KB of counters per
    # work-item would spill on a GPU (and the whole sort is laid out for a CPU's few
    # long work-items)
    if low > 0 and n >= MSD_MIN and (dev.is_cpu or dev.is_oclgrind) and \
            scatter(keys, values, k2, v2, low, 8, check_skew=True):
        passes = -(-low // LOCAL_DIGIT_BITS)
        dev.run(ks["radix_local"], 256, k2, v2, keys, values, n, hist, nblocks,
                -(-low // passes), passes, local=1, timer=timer, stage=stage)
        return (k2, v2) if passes % 2 == 0 else (keys, values)
    src_k, src_v, dst_k, dst_v = keys, values, k2, v2
    for shift in range(0, key_bits, 8):
        scatter(src_k, src_v, dst_k, dst_v, shift, min(8, key_bits - shift))
        src_k, src_v, dst_k, dst_v = dst_k, dst_v, src_k, src_v
    return src_k, src_v

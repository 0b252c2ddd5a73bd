/* Device primitives: exclusive prefix scan and LSD radix sort of (key, value) pairs.
 * KEY_T is uint or ulong (set by the host's build options). */
#include "bvh.h"

#ifndef KEY_T
#define KEY_T uint
#endif

#define SCAN_WG 128
#define SCAN_ITEMS 8
#define SCAN_BLOCK (SCAN_WG * SCAN_ITEMS)

/* Sum of each SCAN_BLOCK-sized block of `in`. */
kernel __attribute__((reqd_work_group_size(SCAN_WG, 1, 1)))
void scan_block_sums(global const uint *in, uint n, global uint *block_sums)
{
    local uint part[SCAN_WG];
    uint lid = get_local_id(0);
    uint base = get_group_id(0) * SCAN_BLOCK + lid * SCAN_ITEMS;
    uint s = 0;
    for (uint k = 0; k < SCAN_ITEMS; ++k)
        if (base + k < n) s += in[base + k];
    part[lid] = s;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint off = SCAN_WG / 2; off > 0; off >>= 1) {
        if (lid < off) part[lid] += part[lid + off];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) block_sums[get_group_id(0)] = part[0];
}

/* Exclusive scan of each block, offset by block_offsets[group] when given.
 * In place is allowed (out == in). The last group writes the grand total. */
kernel __attribute__((reqd_work_group_size(SCAN_WG, 1, 1)))
void scan_exclusive(global const uint *in, uint n, global const uint *block_offsets,
                    uint has_offsets, global uint *out, global uint *total)
{
    local uint part[SCAN_WG];
    uint lid = get_local_id(0);
    uint g = get_group_id(0);
    uint base = g * SCAN_BLOCK + lid * SCAN_ITEMS;
    uint vals[SCAN_ITEMS];
    uint s = 0;
    for (uint k = 0; k < SCAN_ITEMS; ++k) {
        vals[k] = (base + k < n) ? in[base + k] : 0u;
        s += vals[k];
    }
    part[lid] = s;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint off = 1; off < SCAN_WG; off <<= 1) {  /* Hillis-Steele, inclusive */
        uint v = (lid >= off) ? part[lid - off] : 0u;
        barrier(CLK_LOCAL_MEM_FENCE);
        part[lid] += v;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    uint offset = has_offsets ? block_offsets[g] : 0u;
    uint run = offset + part[lid] - s;
    for (uint k = 0; k < SCAN_ITEMS; ++k) {
        if (base + k < n) out[base + k] = run;
        run += vals[k];
    }
    if (g == get_num_groups(0) - 1 && lid == SCAN_WG - 1) total[0] = offset + part[lid];
}

/* The CPU form of the scan: one work-item per chunk of `chunk` values, a sequential
 * loop each. The work-group scans above run each barrier round as a loop over the
 * work-group on a CPU (PoCL), several passes over every value; these make two. */
kernel void scan_chunk_sums(global const uint *in, uint n, uint chunk, global uint *sums)
{
    uint c = get_global_id(0);
    uint b = c * chunk;
    if (b >= n) return;
    uint e = OP_MIN(n, b + chunk), s = 0;
    for (uint i = b; i < e; ++i) s += in[i];
    sums[c] = s;
}

/* Exclusive scan of each chunk, offset by offsets[chunk] when given; in place allowed.
 * The last chunk writes the grand total. */
kernel void scan_chunks(global const uint *in, uint n, uint chunk, global const uint *offsets,
                        uint has_offsets, global uint *out, global uint *total)
{
    uint c = get_global_id(0);
    uint b = c * chunk;
    if (b >= n) return;
    uint e = OP_MIN(n, b + chunk);
    uint run = has_offsets ? offsets[c] : 0u;
    for (uint i = b; i < e; ++i) {
        uint v = in[i];
        out[i] = run;
        run += v;
    }
    if (e == n) total[0] = run;
}

/* Radix sort, one work-item per block of keys: on a CPU each block is a sequential,
 * cache-friendly loop, and stability is free. 8-bit digits (digit_mask drops the bits
 * above key_bits in the last pass); hist is digit-major ([256][nblocks]) so one
 * exclusive scan yields every block's scatter offsets. */
kernel void radix_histogram(global const KEY_T *keys, uint n, uint shift, uint digit_mask,
                            uint block_size, uint nblocks, global uint *hist)
{
    uint b = get_global_id(0);
    if (b >= nblocks) return;
    uint cnt[256];
    for (uint d = 0; d < 256; ++d) cnt[d] = 0;
    uint begin = b * block_size;
    uint end = min(n, begin + block_size);
    for (uint i = begin; i < end; ++i) cnt[(uint)(keys[i] >> shift) & digit_mask]++;
    for (uint d = 0; d < 256; ++d) hist[d * nblocks + b] = cnt[d];
}

kernel void radix_scatter(global const KEY_T *keys_in, global const uint *vals_in, uint n,
                          uint shift, uint digit_mask, uint block_size, uint nblocks,
                          global const uint *offsets, global KEY_T *keys_out,
                          global uint *vals_out)
{
    uint b = get_global_id(0);
    if (b >= nblocks) return;
    uint off[256];
    for (uint d = 0; d < 256; ++d) off[d] = offsets[d * nblocks + b];
    uint begin = b * block_size;
    uint end = min(n, begin + block_size);
    for (uint i = begin; i < end; ++i) {
        KEY_T k = keys_in[i];
        uint p = off[(uint)(k >> shift) & digit_mask]++;
        keys_out[p] = k;
        vals_out[p] = vals_in[i];
    }
}

/* The one-work-item sorts of a CPU (prims.py radix_sort): radix_local's buckets and
 * radix_small's whole small arrays. */
#define LOCAL_DIGIT_BITS 12
#define LOCAL_INSERTION 64

/* Sorts pairs [begin, end) by their low `bits` key bits in one work-item: `passes`
 * stable LSD passes of `digit_bits` bits (<= LOCAL_DIGIT_BITS; the last one only up to
 * `bits`), ping-ponging between a and b, so the result is in a after an even number of
 * passes, else in b; up to LOCAL_INSERTION pairs, where the counters would cost more
 * than the pairs, a stable insertion sort in a (copied to b after an odd number of
 * passes). */
inline void sort_range(global KEY_T *keys_a, global uint *vals_a, global KEY_T *keys_b,
                       global uint *vals_b, uint begin, uint end, uint bits, uint digit_bits,
                       uint passes)
{
    if (end - begin <= LOCAL_INSERTION) {
        KEY_T low = bits >= 8u * sizeof(KEY_T) ? ~(KEY_T)0 : ((KEY_T)1 << bits) - 1u;
        for (uint i = begin + 1; i < end; ++i) {
            KEY_T k = keys_a[i];
            uint v = vals_a[i], j = i;
            for (; j > begin && (keys_a[j - 1] & low) > (k & low); --j) {
                keys_a[j] = keys_a[j - 1];
                vals_a[j] = vals_a[j - 1];
            }
            keys_a[j] = k;
            vals_a[j] = v;
        }
        if (passes & 1u)
            for (uint i = begin; i < end; ++i) { keys_b[i] = keys_a[i]; vals_b[i] = vals_a[i]; }
        return;
    }
    uint cnt[1u << LOCAL_DIGIT_BITS];
    global KEY_T *sk = keys_a, *dk = keys_b;
    global uint *sv = vals_a, *dv = vals_b;
    for (uint p = 0; p < passes; ++p) {
        uint shift = p * digit_bits;
        uint ndig = 1u << OP_MIN(digit_bits, bits - shift);
        for (uint k = 0; k < ndig; ++k) cnt[k] = 0;
        for (uint i = begin; i < end; ++i) cnt[(uint)(sk[i] >> shift) & (ndig - 1u)]++;
        uint run = begin;
        for (uint k = 0; k < ndig; ++k) { uint c = cnt[k]; cnt[k] = run; run += c; }
        for (uint i = begin; i < end; ++i) {
            KEY_T k = sk[i];
            uint q = cnt[(uint)(k >> shift) & (ndig - 1u)]++;
            dk[q] = k;
            dv[q] = sv[i];
        }
        global KEY_T *t = sk; sk = dk; dk = t;
        global uint *u = sv; sv = dv; dv = u;
    }
}

/* The second half of the MSD-first sort (prims.py radix_sort): after one scatter by
 * the top 8 bits, bucket spread_index(g) of the 256, [offsets[d * nblocks], the next
 * bucket's start), is sorted by its bits below the top digit (sort_range). A bucket
 * (~n / 256 pairs) stays in the core's cache through its passes, which the whole-array
 * passes do not, and wider digits there cost nothing (1.31M pairs: ~35% less than four
 * 8-bit passes). */
kernel void radix_local(global KEY_T *keys_a, global uint *vals_a, global KEY_T *keys_b,
                        global uint *vals_b, uint n, global const uint *offsets, uint nblocks,
                        uint digit_bits, uint passes)
{
    uint d = spread_index(get_global_id(0), get_global_size(0));
    if (d >= 256u) return;
    uint begin = offsets[d * nblocks];
    uint end = d < 255u ? offsets[(d + 1) * nblocks] : n;
    sort_range(keys_a, vals_a, keys_b, vals_b, begin, end, passes * digit_bits, digit_bits,
               passes);
}

/* A small array whole, in one work-item (prims.py SMALL_SORT): one launch instead of
 * a histogram, scan and scatter per 8-bit digit. */
kernel void radix_small(global KEY_T *keys_a, global uint *vals_a, global KEY_T *keys_b,
                        global uint *vals_b, uint n, uint key_bits, uint digit_bits,
                        uint passes)
{
    if (get_global_id(0) == 0)
        sort_range(keys_a, vals_a, keys_b, vals_b, 0u, n, key_bits, digit_bits, passes);
}

kernel void iota(global uint *out, uint n)
{
    uint i = get_global_id(0);
    if (i < n) out[i] = i;
}

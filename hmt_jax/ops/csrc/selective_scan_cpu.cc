// The selective scan's core as a CPU kernel for XLA's FFI (hmt_jax/ops/scan_native.py).
//
// Same algorithm as hmt_jax/ops/scan_fused.py: a sequential scan that discretises inside the
// step and never materialises (B, D, L, N); the backward recomputes each chunk's states from
// the state saved at the chunk's start. What a C++ loop buys over lax.scan on XLA:CPU is
// the per-step cost: XLA's loop overhead (~10 us a step) is as large as the step's
// arithmetic, here a step is a few hundred vector instructions with the state in registers.
//
// Layout: W channels of one (batch, group) problem share a vector (lanes = channels; W is
// the target's native width: 16 with AVX-512, 8 with AVX, else 4), so
// the state x[n] of a block is N vectors, exp(delta A) is a vector op per n, the sums over n
// (y, and the delta/u gradients) are vertical adds, and only the B/C gradients (sums over
// channels) need horizontal sums: per position, a group's 2 x W/2 of them in one transpose.
// Shapes (row-major, float32): u, delta, y (B, D, L); A (D, N); Bm, Cm (B, G, N, L);
// checkpoints (B, G, nblk16, nchunks, N, 16) with nblk16 = ceil((D / G) / 16) whatever W is
// (the interface's layout: a 16-channel block holds 16 / W of the kernel's blocks).

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <functional>
#include <memory>
#include <mutex>
#include <vector>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Lanes per vector: the target's register width. GCC keeps a vector wider than the target's
// registers in memory and lowers comparisons on it to scalar code: on AVX2 the 16-lane build
// ran the forward 2.4x and the backward 1.9x slower than this 8-lane one (docs/scan.md).
#if defined(__AVX512F__)
#define HMT_W 16
#elif defined(__AVX__)
#define HMT_W 8
#else
#define HMT_W 4
#endif
constexpr int W = HMT_W;
constexpr int CW = 16;       // lanes of the checkpoint layout (the interface's, fixed)
constexpr int R = CW / W;    // kernel blocks per checkpoint block
typedef float vf __attribute__((vector_size(W * sizeof(float))));
typedef int32_t vi __attribute__((vector_size(W * sizeof(float))));

constexpr float kLog2e = 1.4426950408889634f;
constexpr float kLn2 = 0.6931471805599453f;

// The per-state loops must be unrolled for the state to stay in registers; GCC does not do
// it by itself for bodies this long.
#define UNROLL_N _Pragma("GCC unroll 32")

inline vf splat(float s) { return vf{} + s; }

// Lane-wise max, min and comparison (masks of all-ones lanes), named for readability.
inline vf vmax(vf a, vf b) { return a > b ? a : b; }
inline vf vmin(vf a, vf b) { return a < b ? a : b; }
inline vi vgt(vf a, vf b) { return a > b; }
// mask ? a : b by bits, for masks from vgt
inline vf select(vi mask, vf a, vf b) { return (vf)(((vi)a & mask) | ((vi)b & ~mask)); }
inline vf vabs(vf x) { return (vf)((vi)x & 0x7fffffff); }

// 2^t per lane: t = k + f with f in [-0.5, 0.5], 2^f by a degree-5 polynomial fitted for
// relative error (7.7e-8 over the interval, about one float32 ulp), times 2^k.
inline vf exp2_poly(vf f) {
  vf p = splat(0.0013266970636323094f);
  p = p * f + 0.009675459936261177f;
  p = p * f + 0.05550742521882057f;
  p = p * f + 0.24022121727466583f;
  p = p * f + 0.6931469440460205f;
  return p * f + 1.0000001192092896f;
}

#if defined(__AVX512F__)
// AVX-512: round and scale are one instruction each, and vscalefps saturates to 0 / inf by
// itself, so no clamping: 9 instructions per 16 exps (the portable path below takes 14).
inline vf exp2v(vf t) {
  const __m512 tt = (__m512)t;
  const __m512 r = _mm512_roundscale_ps(tt, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  const vf f = t - (vf)r;
  return (vf)_mm512_scalef_ps((__m512)exp2_poly(f), r);
}
#else
// Portable: rounding by the 1.5 * 2^23 trick and 2^k through the exponent bits. t is clamped
// to [-126, 126]: below, exp(delta A) is under 1.2e-38 (a decayed state), above it would
// overflow in the reference too.
inline vf exp2v(vf t) {
  t = vmin(vmax(t, splat(-126.0f)), splat(126.0f));
  const vf magic = splat(12582912.0f);
  vf tm = t + magic;
  vf f = t - (tm - magic);
  vi k = (vi)tm - (vi)magic;
  return (vf)((vi)exp2_poly(f) + (k << 23));
}
#endif

inline vf vexp(vf x) { return exp2v(x * kLog2e); }

inline vf sigmoid(vf x) { return 1.0f / (1.0f + vexp(-x)); }

// log(w) for w in [1, 2]: w = m 2^e with m in [sqrt(1/2), sqrt(2)), log(m) = 2 atanh(s) with
// s = (m - 1) / (m + 1), |s| < 0.172, by its series to s^9 (error under 1e-9).
inline vf log_1_2(vf w) {
  vi bits = (vi)w;
  vi e = (bits >> 23) - 127;
  vf m = (vf)((bits & 0x7fffff) | 0x3f800000);
  const vi big = vgt(m, splat(1.41421356f));
  m = select(big, m * 0.5f, m);
  e -= big;  // true lanes are -1
  vf sq = (m - 1.0f) / (m + 1.0f);
  vf s2 = sq * sq;
  vf series = 1.0f + s2 * (1.0f / 3 + s2 * (1.0f / 5 + s2 * (1.0f / 7 + s2 * (1.0f / 9))));
  return __builtin_convertvector(e, vf) * kLn2 + 2.0f * sq * series;
}

// softplus(x) = max(x, 0) + log1p(exp(-|x|)), the form jax.nn.softplus uses, with
// log1p(t) = log(w) + (t - (w - 1)) / w for w = 1 + t rounded (the rounding error of w,
// corrected to first order). sigmoid(x), softplus's derivative, shares exp(-|x|) and 1 / w:
// it is 1 / w or t / w.
inline vf softplus(vf x, vf* sig) {
  const vf ax = vabs(x);
  vf t = vexp(-ax);
  vf w = 1.0f + t;
  vf r = 1.0f / w;
  vf l1p = log_1_2(w) + (t - (w - 1.0f)) * r;
  // x >= 0 is not x < 0, NaN aside: vgt(0, x) is false for x = 0, as x >= 0 is true
  if (sig) *sig = select(vgt(splat(0.0f), x), t, splat(1.0f)) * r;
  return vmax(x, vf{}) + l1p;
}

// The sums of W vectors' lanes in one vector, r[k] = sum(v[k]): a transpose by halves
// (each stage folds pairs of vectors, halving the lanes each one's partial sums take),
// W - 1 pairwise shuffles and adds instead of W horizontal sums or W partial-sum vectors
// kept in memory. The backward's dB and dC sums over channels go through it once per
// position. fold's stage 0 puts a's halves' sums in the low half and b's in the high half;
// each later stage halves the segments again, down to one lane per vector.
constexpr int kRed = W / 2;
#if HMT_W == 16
inline vf fold(vf a, vf b, int stage) {
  switch (stage) {
    case 0:
      return __builtin_shufflevector(a, b, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23) +
             __builtin_shufflevector(a, b, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
    case 1:
      return __builtin_shufflevector(a, b, 0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27) +
             __builtin_shufflevector(a, b, 4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28, 29, 30, 31);
    case 2:
      return __builtin_shufflevector(a, b, 0, 1, 4, 5, 8, 9, 12, 13, 16, 17, 20, 21, 24, 25, 28, 29) +
             __builtin_shufflevector(a, b, 2, 3, 6, 7, 10, 11, 14, 15, 18, 19, 22, 23, 26, 27, 30, 31);
    default:
      return __builtin_shufflevector(a, b, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30) +
             __builtin_shufflevector(a, b, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
  }
}
#elif HMT_W == 8
inline vf fold(vf a, vf b, int stage) {
  switch (stage) {
    case 0:
      return __builtin_shufflevector(a, b, 0, 1, 2, 3, 8, 9, 10, 11) +
             __builtin_shufflevector(a, b, 4, 5, 6, 7, 12, 13, 14, 15);
    case 1:
      return __builtin_shufflevector(a, b, 0, 1, 4, 5, 8, 9, 12, 13) +
             __builtin_shufflevector(a, b, 2, 3, 6, 7, 10, 11, 14, 15);
    default:
      return __builtin_shufflevector(a, b, 0, 2, 4, 6, 8, 10, 12, 14) +
             __builtin_shufflevector(a, b, 1, 3, 5, 7, 9, 11, 13, 15);
  }
}
#else
inline vf fold(vf a, vf b, int stage) {
  return stage == 0 ? __builtin_shufflevector(a, b, 0, 1, 4, 5) + __builtin_shufflevector(a, b, 2, 3, 6, 7)
                    : __builtin_shufflevector(a, b, 0, 2, 4, 6) + __builtin_shufflevector(a, b, 1, 3, 5, 7);
}
#endif
inline vf lane_sums(const vf* v) {
  vf cur[W];
  for (int m = 0; m < W; ++m) cur[m] = v[m];
  int stage = 0;
  for (int count = W; count > 1; count /= 2, ++stage)
    for (int m = 0; m < count / 2; ++m) cur[m] = fold(cur[2 * m], cur[2 * m + 1], stage);
  return cur[0];
}

// Runs fn(0..total-1) on XLA's intra-op pool and the calling thread. The caller takes work
// too and waits only for items that were claimed, so a helper the pool starts late (or
// never) cannot deadlock it; the shared state outlives the call for such a helper.
struct Work {
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
  int64_t total = 0;
  std::mutex mu;
  std::condition_variable cv;
};

void run_items(Work& w, const std::function<void(int64_t)>& fn) {
  for (int64_t i; (i = w.next.fetch_add(1)) < w.total;) {
    fn(i);
    if (w.done.fetch_add(1) + 1 == w.total) {
      std::lock_guard<std::mutex> lock(w.mu);
      w.cv.notify_all();
    }
  }
}

void parallel_for(ffi::ThreadPool& pool, int64_t total, const std::function<void(int64_t)>& fn) {
  int64_t helpers = std::min<int64_t>(pool.num_threads(), total) - 1;
  if (helpers <= 0) {
    for (int64_t i = 0; i < total; ++i) fn(i);
    return;
  }
  auto w = std::make_shared<Work>();
  w->total = total;
  // fn lives on this frame: a helper only calls it for an item it claimed, and this frame
  // waits for every claimed item, so no helper calls it after we return.
  auto shared_fn = std::make_shared<std::function<void(int64_t)>>(fn);
  for (int64_t h = 0; h < helpers; ++h) {
    pool.Schedule([w, shared_fn] { run_items(*w, *shared_fn); });
  }
  run_items(*w, fn);
  std::unique_lock<std::mutex> lock(w->mu);
  w->cv.wait(lock, [&] { return w->done.load() == w->total; });
}

struct Dims {
  int64_t b, d, l, n, g, dg, nblk, nblk16, chunk, nchunks;  // nblk: of W channels
  bool softplus, has_z;
};

Dims dims_of(const ffi::Buffer<ffi::F32>& u, const ffi::Buffer<ffi::F32>& A,
             const ffi::Buffer<ffi::F32>& Bm, int64_t chunk, bool softplus, bool has_z) {
  Dims s;
  auto ud = u.dimensions();
  auto bd = Bm.dimensions();
  s.b = ud[0];
  s.d = ud[1];
  s.l = ud[2];
  s.n = A.dimensions()[1];
  s.g = bd[1];
  s.dg = s.d / s.g;
  s.nblk = (s.dg + W - 1) / W;
  s.nblk16 = (s.dg + CW - 1) / CW;
  s.chunk = chunk;
  s.nchunks = (s.l + chunk - 1) / chunk;
  s.softplus = softplus;
  s.has_z = has_z;
  return s;
}

// rows[lane * stride + t] (lanes < width) -> tile[t] lanes; missing lanes read as zero.
// With AVX-512 a tile vector is one masked gather: element-wise inserts through memory
// cost a failed store-to-load forward per vector.
inline void load_tile(const float* rows, int64_t stride, int width, int64_t steps, vf* tile) {
#if defined(__AVX512F__)
  if (stride * W < (int64_t(1) << 31)) {
    const __m512i idx = _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(static_cast<int>(stride)));
    const __mmask16 mask = static_cast<__mmask16>((1u << width) - 1);
    for (int64_t t = 0; t < steps; ++t)
      tile[t] = (vf)_mm512_mask_i32gather_ps(_mm512_setzero_ps(), mask, idx, rows + t, 4);
    return;
  }
#endif
  for (int64_t t = 0; t < steps; ++t) tile[t] = vf{};
  for (int lane = 0; lane < width; ++lane) {
    const float* r = rows + lane * stride;
    for (int64_t t = 0; t < steps; ++t) tile[t][lane] = r[t];
  }
}

// tile[t] lanes -> rows[lane * stride + t]. With AVX-512 a row's 16 consecutive positions are
// one gather from the tile and, where the row is 64-byte aligned, one streaming store: the
// outputs are written once and read by the next op, so caching them (and reading each line
// before writing it) only costs bandwidth, which the backward is short of.
inline void store_tile(const vf* tile, int width, int64_t steps, float* rows, int64_t stride) {
  for (int lane = 0; lane < width; ++lane) {
    float* r = rows + lane * stride;
    int64_t t = 0;
#if defined(__AVX512F__)
    const __m512i idx = _mm512_setr_epi32(0, 16, 32, 48, 64, 80, 96, 112, 128, 144, 160, 176,
                                          192, 208, 224, 240);
    const float* col = reinterpret_cast<const float*>(tile) + lane;
    const bool aligned = reinterpret_cast<uintptr_t>(r) % 64 == 0;
    for (; t + W <= steps; t += W) {
      const __m512 v = _mm512_i32gather_ps(idx, col + t * W, 4);
      if (aligned)
        _mm512_stream_ps(r + t, v);
      else
        _mm512_storeu_ps(r + t, v);
    }
#endif
    for (; t < steps; ++t) r[t] = tile[t][lane];
  }
}

// Makes the streaming stores visible before the kernel returns.
inline void store_fence() {
#if defined(__AVX512F__)
  _mm_sfence();
#endif
}

// Prefetching the next tile's rows. The tiles gather 16 rows (or N rows of B/C) that lie a
// whole sequence apart, more streams than the hardware prefetcher follows: without this the
// backward spent a third of its time waiting on the first line of a row. The rows are
// queued and issued a few per step of the compute loop, because ~200 prefetches at once
// stall on the line fill buffers.
struct Prefetch {
  static constexpr int kMax = 160;
  const float* rows[kMax];
  int count = 0, lines = 0, next = 0;
  void reset(int64_t steps) {
    count = next = 0;
    lines = static_cast<int>((steps + 15) / 16);
  }
  void add(const float* first, int64_t stride, int nrows) {
    for (int r = 0; r < nrows && count < kMax; ++r) rows[count++] = first + r * stride;
  }
  // issues the queued rows spread evenly over `steps` calls
  inline void step(int64_t t, int64_t steps) {
    const int64_t until = steps > 0 ? (count * (t + 1) + steps - 1) / steps : count;
    for (; next < until && next < count; ++next)
      for (int i = 0; i < lines; ++i) __builtin_prefetch(rows[next] + 16 * i);
  }
};

// A (D, N) of one block's channels, scaled by log2(e) so that exp(delta A) = 2^(delta a2).
inline void load_a2(const float* A, int64_t n, int64_t d0, int width, vf* a2) {
  for (int64_t j = 0; j < n; ++j) a2[j] = vf{};
  for (int lane = 0; lane < width; ++lane)
    for (int64_t j = 0; j < n; ++j) a2[j][lane] = A[(d0 + lane) * n + j] * kLog2e;
}

inline vf load_lanes(const float* v, int64_t d0, int width) {
  vf out = vf{};
  for (int lane = 0; lane < width; ++lane) out[lane] = v[d0 + lane];
  return out;
}

// The inputs and per-channel parameters of one block of channels.
struct Block {
  int64_t b, g, bg, blk, d0, row0;  // row0: offset of the block's first row in (B, D, L)
  int width;
  const float* Bp;  // B[b, g]: (N, L)
  const float* Cp;
};

Block block_of(const Dims& s, int64_t bg, int64_t blk, const float* Bm, const float* Cm) {
  Block k;
  k.bg = bg;
  k.b = bg / s.g;
  k.g = bg % s.g;
  k.blk = blk;
  k.d0 = k.g * s.dg + blk * W;
  k.width = static_cast<int>(std::min<int64_t>(W, s.dg - blk * W));
  k.row0 = (k.b * s.d + k.d0) * s.l;
  k.Bp = Bm + bg * s.n * s.l;
  k.Cp = Cm + bg * s.n * s.l;
  return k;
}

// Where kernel block blk of problem bg keeps its chunk-c state: N vectors CW floats apart
// (its lanes of a 16-channel block of the checkpoint layout).
template <typename F>  // float or const float
inline F* ckpt_at(const Dims& s, F* ckpt, int64_t bg, int64_t blk, int64_t c) {
  return ckpt + (((bg * s.nblk16 + blk / R) * s.nchunks + c) * s.n) * CW + (blk % R) * W;
}

// delta' = softplus(delta + bias) (or without softplus) of a tile, and d delta'/d delta.
inline void discretise(const Dims& s, vf bias, int64_t steps, vf* dt, vf* sig) {
  for (int64_t t = 0; t < steps; ++t) {
    const vf pre = dt[t] + bias;
    if (s.softplus) {
      dt[t] = softplus(pre, sig ? &sig[t] : nullptr);
    } else {
      dt[t] = pre;
    }
  }
}

// The state loops run over groups of G states with G a compile-time constant, so that a
// group's state (and in the backward its adjoint and dA sums) lives in registers: with all
// 16 states and their accumulators live at once the compiler spilled ~2 vectors a state
// and step. Sums over the states (y, and the delta / u gradients) go through per-position
// tiles between groups. NS is N when it is one of the compiled sizes, 0 for any other N,
// which then runs one state per group.
constexpr int kGroupFwd = W == 16 ? 16 : 8;  // 16 zmm registers of state, or 8 ymm / xmm ones
template <int NS>
constexpr int group_fwd() { return NS == 0 ? 1 : (NS < kGroupFwd ? NS : kGroupFwd); }
template <int NS>
constexpr int group_bwd() { return NS == 0 ? 1 : (NS < kRed ? NS : kRed); }

template <int NS>
void forward_block(const Dims& s, const float* u, const float* delta, const float* A,
                   const float* Bm, const float* Cm, const float* Dp, const float* biasp,
                   const float* z, float* out, float* ckpt, int64_t item) {
  constexpr int G = group_fwd<NS>();
  const int64_t n = s.n;
  const Block k = block_of(s, item / s.nblk, item % s.nblk, Bm, Cm);
  const vf dskip = load_lanes(Dp, k.d0, k.width), bias = load_lanes(biasp, k.d0, k.width);
  // a2 stays in memory (an operand of the multiply); the state of all groups between chunks
  std::vector<vf> a2(n), state(n, vf{}), ut(s.chunk), dt(s.chunk), yt(s.chunk), zt(s.chunk);
  load_a2(A, n, k.d0, k.width, a2.data());
  Prefetch pf;
  for (int64_t c = 0; c < s.nchunks; ++c) {
    const int64_t l0 = c * s.chunk, steps = std::min(s.chunk, s.l - l0);
    float* saved = ckpt_at(s, ckpt, k.bg, k.blk, c);
    for (int64_t j = 0; j < n; ++j) std::memcpy(saved + j * CW, &state[j], sizeof(vf));
    pf.reset(0);
    if (c + 1 < s.nchunks) {
      const int64_t l1 = l0 + s.chunk;
      pf.reset(std::min(s.chunk, s.l - l1));
      pf.add(u + k.row0 + l1, s.l, k.width);
      pf.add(delta + k.row0 + l1, s.l, k.width);
      pf.add(k.Bp + l1, s.l, static_cast<int>(n));
      pf.add(k.Cp + l1, s.l, static_cast<int>(n));
      if (s.has_z) pf.add(z + k.row0 + l1, s.l, k.width);
    }
    load_tile(u + k.row0 + l0, s.l, k.width, steps, ut.data());
    load_tile(delta + k.row0 + l0, s.l, k.width, steps, dt.data());
    discretise(s, bias, steps, dt.data(), nullptr);
    for (int64_t t = 0; t < steps; ++t) yt[t] = dskip * ut[t];
    for (int64_t j0 = 0; j0 < n; j0 += G) {
      vf x[G];  // copied by value loops, not std::copy: a taken address kept it in memory
      for (int j = 0; j < G; ++j) x[j] = state[j0 + j];
      const vf* a2g = &a2[j0];
      const float* Bg = k.Bp + j0 * s.l + l0;
      const float* Cg = k.Cp + j0 * s.l + l0;
      for (int64_t t = 0; t < steps; ++t) {
        if (j0 == 0) pf.step(t, steps);
        const vf dl = dt[t], du = dl * ut[t];
        vf acc = yt[t];
        UNROLL_N
        for (int j = 0; j < G; ++j) {
          const vf a = exp2v(dl * a2g[j]);
          x[j] = a * x[j] + du * Bg[j * s.l + t];
          acc += x[j] * Cg[j * s.l + t];
        }
        yt[t] = acc;
      }
      for (int j = 0; j < G; ++j) state[j0 + j] = x[j];
    }
    if (s.has_z) {
      load_tile(z + k.row0 + l0, s.l, k.width, steps, zt.data());
      for (int64_t t = 0; t < steps; ++t) yt[t] *= zt[t] * sigmoid(zt[t]);
    }
    store_tile(yt.data(), k.width, steps, out + k.row0 + l0, s.l);
  }
  store_fence();
}

struct Grads {
  float *du, *ddelta, *dA, *dB, *dC, *dD, *dbias, *dz;
};

// The backward of one (batch, group) problem over all its blocks, chunks in reverse.
template <int NS>
void backward_problem(const Dims& s, const float* u, const float* delta, const float* A,
                      const float* Bm, const float* Cm, const float* Dp, const float* biasp,
                      const float* z, const float* dout, const float* ckpt, const Grads& gr,
                      int64_t parts, int64_t item) {
  constexpr int GB = group_bwd<NS>();
  static_assert(GB <= kRed, "a group's dB and dC sums share one vector");
  const int64_t n = s.n;
  const int64_t T = s.chunk;
  // this item's channel blocks [b0, b1) of problem bg; it writes partial dB / dC number part
  const int64_t bg = item / parts, part = item % parts;
  const int64_t b0 = part * s.nblk / parts, b1 = (part + 1) * s.nblk / parts, nb = b1 - b0;

  std::vector<vf> a2(nb * n), adj(nb * n, vf{}), dAacc(nb * n, vf{});
  std::vector<vf> dDacc(nb, vf{}), dbacc(nb, vf{}), dskip(nb), bias(nb), x0(n);
  // one group's decays and states over a chunk; per (position, group) the sums over
  // channels of dB and dC (lanes [0, GB) and [kRed, kRed + GB))
  const int64_t ngroups = n / GB;
  std::vector<vf> as(T * GB), xs((T + 1) * GB), bcs(T * ngroups);
  std::vector<vf> ut(T), dt(T), sig(T), dyt(T), zt(T), yp(T), sa(T), hb(T);
  // the chunk's B and C position-major, (T, N): every block reads them, and at a constant
  // offset from one pointer a step (from N rows a sequence apart, the row pointers did not
  // fit in registers and were reloaded for every broadcast)
  std::vector<float> bt(T * n), ct(T * n);
  Prefetch pf;
  for (int64_t i = 0; i < nb; ++i) {
    const Block k = block_of(s, bg, b0 + i, Bm, Cm);
    load_a2(A, n, k.d0, k.width, &a2[i * n]);
    dskip[i] = load_lanes(Dp, k.d0, k.width);
    bias[i] = load_lanes(biasp, k.d0, k.width);
  }
  for (int64_t c = s.nchunks - 1; c >= 0; --c) {
    const int64_t l0 = c * T, steps = std::min(T, s.l - l0);
    {
      const float* Bc = Bm + bg * n * s.l + l0;
      const float* Cc = Cm + bg * n * s.l + l0;
      for (int64_t j = 0; j < n; ++j)
        for (int64_t t = 0; t < steps; ++t) {
          bt[t * n + j] = Bc[j * s.l + t];
          ct[t * n + j] = Cc[j * s.l + t];
        }
    }
    for (int64_t i = 0; i < nb; ++i) {
      const int64_t blk = b0 + i;
      const Block k = block_of(s, bg, blk, Bm, Cm);
      const vf* a2b = &a2[i * n];
      const vf dsk = dskip[i];
      pf.reset(0);
      {  // the next (block, chunk) in this loop order: the following block, or the previous
         // chunk's first block (and its B/C)
        const bool last = blk + 1 == b1;
        const int64_t pc = last ? c - 1 : c;
        if (pc >= 0) {
          const Block nk = block_of(s, bg, last ? b0 : blk + 1, Bm, Cm);
          const int64_t pl = pc * T;
          pf.reset(std::min(T, s.l - pl));
          pf.add(u + nk.row0 + pl, s.l, nk.width);
          pf.add(delta + nk.row0 + pl, s.l, nk.width);
          pf.add(dout + nk.row0 + pl, s.l, nk.width);
          if (s.has_z) pf.add(z + nk.row0 + pl, s.l, nk.width);
          if (last) {
            pf.add(k.Bp + pl, s.l, static_cast<int>(n));
            pf.add(k.Cp + pl, s.l, static_cast<int>(n));
          }
        }
      }
      const float* saved = ckpt_at(s, ckpt, bg, blk, c);
      for (int64_t j = 0; j < n; ++j) std::memcpy(&x0[j], saved + j * CW, sizeof(vf));
      load_tile(u + k.row0 + l0, s.l, k.width, steps, ut.data());
      load_tile(delta + k.row0 + l0, s.l, k.width, steps, dt.data());
      discretise(s, bias[i], steps, dt.data(), sig.data());
      load_tile(dout + k.row0 + l0, s.l, k.width, steps, dyt.data());

      if (s.has_z) {  // out = y silu(z): dy = dout silu(z); dz = dout silu'(z) y, y below
        load_tile(z + k.row0 + l0, s.l, k.width, steps, zt.data());
        for (int64_t t = 0; t < steps; ++t) {
          const vf zz = zt[t], sz = sigmoid(zz), g = dyt[t];
          dyt[t] = g * zz * sz;
          zt[t] = g * sz * (1.0f + zz * (1.0f - sz));
          yp[t] = dsk * ut[t];
        }
      }
      // Per group of GB states: recompute the chunk's decays a[l] and states x[l] from the
      // checkpoint (xs[0] is the entry state, xs[l + 1] = x[l]), then run the adjoint
      // h[l] = C[l] dy[l] + a[l+1] h[l+1] backwards over them. A group's tiles are
      // (T + 1) x GB vectors, so they stay near L1 between the two passes.
      const bool first = i == 0;
      for (int64_t t = 0; t < steps; ++t) sa[t] = hb[t] = vf{};
      for (int64_t j0 = 0; j0 < n; j0 += GB) {
        const vf* a2g = a2b + j0;
        {
          vf cur[GB];
          for (int j = 0; j < GB; ++j) xs[j] = cur[j] = x0[j0 + j];
          for (int64_t t = 0; t < steps; ++t) {
            if (j0 == 0) pf.step(t, steps);
            const vf dl = dt[t], dlu = dl * ut[t];
            const float* Bt = &bt[t * n + j0];
            const float* Ct = &ct[t * n + j0];
            vf acc = vf{};
            UNROLL_N
            for (int j = 0; j < GB; ++j) {
              const vf a = exp2v(dl * a2g[j]);
              cur[j] = a * cur[j] + dlu * Bt[j];
              as[t * GB + j] = a;
              xs[(t + 1) * GB + j] = cur[j];
              if (s.has_z) acc += cur[j] * Ct[j];
            }
            if (s.has_z) yp[t] += acc;
          }
        }
        vf carry[GB], dacc[GB];
        for (int j = 0; j < GB; ++j) {
          carry[j] = adj[i * n + j0 + j];
          dacc[j] = dAacc[i * n + j0 + j];
        }
        vf* bc = &bcs[j0 / GB];  // this group's (dB | dC) sums over channels, per position
        for (int64_t t = steps - 1; t >= 0; --t) {
          const vf dl = dt[t], dlu = dl * ut[t], dyl = dyt[t];
          const float* Bt = &bt[t * n + j0];
          const float* Ct = &ct[t * n + j0];
          vf sat = sa[t], hbt = hb[t];
          vf part[2 * kRed];  // dB terms in [0, GB), dC terms in [kRed, kRed + GB)
          UNROLL_N
          for (int j = 0; j < GB; ++j) {
            const vf h = carry[j] + dyl * Ct[j];
            carry[j] = as[t * GB + j] * h;
            const vf sj = carry[j] * xs[t * GB + j];  // dL/d(delta A): h a x[l-1]
            dacc[j] += sj * dl;
            sat += sj * a2g[j];
            hbt += h * Bt[j];
            part[j] = h * dlu;
            part[kRed + j] = xs[(t + 1) * GB + j] * dyl;
          }
          for (int j = GB; j < kRed; ++j) part[j] = part[kRed + j] = vf{};
          const vf r = lane_sums(part);
          bc[t * ngroups] = first ? r : bc[t * ngroups] + r;
          sa[t] = sat;
          hb[t] = hbt;
        }
        for (int j = 0; j < GB; ++j) {
          adj[i * n + j0 + j] = carry[j];
          dAacc[i * n + j0 + j] = dacc[j];
        }
      }
      if (s.has_z) {
        for (int64_t t = 0; t < steps; ++t) zt[t] *= yp[t];
        store_tile(zt.data(), k.width, steps, gr.dz + k.row0 + l0, s.l);
      }
      vf dDsum = vf{}, dbsum = vf{};
      for (int64_t t = 0; t < steps; ++t) {
        const vf dl = dt[t], ul = ut[t], dyl = dyt[t], hbt = hb[t];
        vf g = sa[t] * kLn2 + ul * hbt;  // a2 = A log2(e), so sum s A = ln(2) sum s a2
        if (s.softplus) g *= sig[t];
        hb[t] = dl * hbt + dyl * dsk;  // du, in place
        sa[t] = g;                     // ddelta, in place
        dbsum += g;
        dDsum += dyl * ul;
      }
      dDacc[i] += dDsum;
      dbacc[i] += dbsum;
      store_tile(hb.data(), k.width, steps, gr.du + k.row0 + l0, s.l);
      store_tile(sa.data(), k.width, steps, gr.ddelta + k.row0 + l0, s.l);
    }
    // this chunk's dB, dC partials: lane k of a group's vector is its state k's sum
    const int64_t partial = part * s.b * s.g * s.n * s.l;
    float* dBp = gr.dB + partial + bg * s.n * s.l + l0;
    float* dCp = gr.dC + partial + bg * s.n * s.l + l0;
    for (int64_t t = 0; t < steps; ++t)
      for (int64_t gi = 0; gi < ngroups; ++gi) {
        const vf r = bcs[t * ngroups + gi];
        for (int j = 0; j < GB; ++j) {
          dBp[(gi * GB + j) * s.l + t] = r[j];
          dCp[(gi * GB + j) * s.l + t] = r[kRed + j];
        }
      }
  }
  const int64_t b = bg / s.g;
  for (int64_t i = 0; i < nb; ++i) {
    const Block k = block_of(s, bg, b0 + i, Bm, Cm);
    for (int lane = 0; lane < k.width; ++lane) {
      const int64_t ch = b * s.d + k.d0 + lane;
      for (int64_t j = 0; j < n; ++j) gr.dA[ch * n + j] = dAacc[i * n + j][lane];
      gr.dD[ch] = dDacc[i][lane];
      gr.dbias[ch] = dbacc[i][lane];
    }
  }
  store_fence();
}

template <typename F>
auto dispatch_n(int64_t n, F&& f) {
  switch (n) {
    case 1: return f(std::integral_constant<int, 1>{});
    case 2: return f(std::integral_constant<int, 2>{});
    case 4: return f(std::integral_constant<int, 4>{});
    case 8: return f(std::integral_constant<int, 8>{});
    case 16: return f(std::integral_constant<int, 16>{});
    case 32: return f(std::integral_constant<int, 32>{});
    default: return f(std::integral_constant<int, 0>{});
  }
}

inline int64_t count(const ffi::Buffer<ffi::F32>& x) {
  return static_cast<int64_t>(x.element_count());
}

ffi::Error check(const Dims& s, const ffi::Buffer<ffi::F32>& delta,
                 const ffi::Buffer<ffi::F32>& Cm, const ffi::Buffer<ffi::F32>& Dp,
                 const ffi::Buffer<ffi::F32>& bias, const ffi::Buffer<ffi::F32>& z,
                 int64_t ckpt_count) {
  if (s.chunk <= 0) return ffi::Error::InvalidArgument("chunk must be positive");
  if (s.g <= 0 || s.d % s.g) return ffi::Error::InvalidArgument("groups must divide D");
  if (count(delta) != s.b * s.d * s.l || count(Cm) != s.b * s.g * s.n * s.l)
    return ffi::Error::InvalidArgument("delta / C shapes do not match u / B");
  if (count(Dp) != s.d || count(bias) != s.d)
    return ffi::Error::InvalidArgument("D / delta_bias must have D elements");
  if (s.has_z && count(z) != s.b * s.d * s.l)
    return ffi::Error::InvalidArgument("z must have the shape of u");
  if (ckpt_count != s.b * s.g * s.nblk16 * s.nchunks * s.n * CW)
    return ffi::Error::InvalidArgument("checkpoint buffer has the wrong size");
  return ffi::Error::Success();
}

using F32 = ffi::Buffer<ffi::F32>;
using R32 = ffi::ResultBuffer<ffi::F32>;

ffi::Error ScanForward(ffi::ThreadPool pool, F32 u, F32 delta, F32 A, F32 Bm, F32 Cm, F32 Dp,
                       F32 bias, F32 z, R32 out, R32 ckpt, int64_t chunk, bool softplus,
                       bool has_z) {
  const Dims s = dims_of(u, A, Bm, chunk, softplus, has_z);
  if (auto err = check(s, delta, Cm, Dp, bias, z, static_cast<int64_t>(ckpt->element_count()));
      !err.success())
    return err;
  const float *pu = u.typed_data(), *pd = delta.typed_data(), *pa = A.typed_data();
  const float *pb = Bm.typed_data(), *pc = Cm.typed_data(), *pD = Dp.typed_data();
  const float *pbias = bias.typed_data(), *pz = z.typed_data();
  float *po = out->typed_data(), *pk = ckpt->typed_data();
  dispatch_n(s.n, [&](auto ns) {
    parallel_for(pool, s.b * s.g * s.nblk, [&](int64_t item) {
      forward_block<decltype(ns)::value>(s, pu, pd, pa, pb, pc, pD, pbias, pz, po, pk, item);
    });
  });
  return ffi::Error::Success();
}

ffi::Error ScanBackward(ffi::ThreadPool pool, F32 u, F32 delta, F32 A, F32 Bm, F32 Cm, F32 Dp,
                        F32 bias, F32 z, F32 dout, F32 ckpt, R32 du, R32 ddelta, R32 dA,
                        R32 dB, R32 dC, R32 dD, R32 dbias, R32 dz, int64_t chunk,
                        bool softplus, bool has_z) {
  const Dims s = dims_of(u, A, Bm, chunk, softplus, has_z);
  if (auto err = check(s, delta, Cm, Dp, bias, z, count(ckpt)); !err.success()) return err;
  const float *pu = u.typed_data(), *pd = delta.typed_data(), *pa = A.typed_data();
  const float *pb = Bm.typed_data(), *pc = Cm.typed_data(), *pD = Dp.typed_data();
  const float *pbias = bias.typed_data(), *pz = z.typed_data(), *pdo = dout.typed_data();
  const float* pk = ckpt.typed_data();
  const Grads gr{du->typed_data(), ddelta->typed_data(), dA->typed_data(),
                 dB->typed_data(), dC->typed_data(),     dD->typed_data(),
                 dbias->typed_data(), dz->typed_data()};
  // dB and dC come as `parts` partial sums (the caller sums them): with fewer (batch, group)
  // problems than threads each problem's channel blocks are split over that many items
  const int64_t per = s.b * s.g * s.n * s.l;
  const int64_t nbc = static_cast<int64_t>(dB->element_count());
  const int64_t parts = nbc / per;
  if (parts < 1 || parts > s.nblk || parts * per != nbc ||
      static_cast<int64_t>(dC->element_count()) != nbc)
    return ffi::Error::InvalidArgument("dB / dC must be (parts, B, G, N, L), parts <= blocks");
  dispatch_n(s.n, [&](auto ns) {
    parallel_for(pool, s.b * s.g * parts, [&](int64_t item) {
      backward_problem<decltype(ns)::value>(s, pu, pd, pa, pb, pc, pD, pbias, pz, pdo, pk, gr,
                                            parts, item);
    });
  });
  return ffi::Error::Success();
}

// The pool and the eight inputs both handlers start with: u, delta (before bias and
// softplus), A, B, C, D, delta_bias, z.
auto BindScanInputs() {
  return ffi::Ffi::Bind()
      .Ctx<ffi::ThreadPool>()
      .Arg<F32>()   // u
      .Arg<F32>()   // delta
      .Arg<F32>()   // A
      .Arg<F32>()   // B
      .Arg<F32>()   // C
      .Arg<F32>()   // D
      .Arg<F32>()   // delta_bias
      .Arg<F32>();  // z
}

}  // namespace

// u, delta, A, B, C, D, delta_bias, z -> out, checkpoints. Absent D / delta_bias are zeros;
// without a gate (has_z false) z is a 1-element placeholder.
XLA_FFI_DEFINE_HANDLER_SYMBOL(HmtSelectiveScanForward, ScanForward,
                              BindScanInputs()
                                  .Ret<F32>()  // out
                                  .Ret<F32>()  // checkpoints
                                  .Attr<int64_t>("chunk")
                                  .Attr<bool>("softplus")
                                  .Attr<bool>("has_z"));

// ... + dout, checkpoints -> du, ddelta, dA, dB, dC, dD, dbias, dz; dA (B, D, N), dD and
// dbias (B, D) are per batch element (summed by the caller), dz a placeholder without z.
XLA_FFI_DEFINE_HANDLER_SYMBOL(HmtSelectiveScanBackward, ScanBackward,
                              BindScanInputs()
                                  .Arg<F32>()  // dout
                                  .Arg<F32>()  // checkpoints
                                  .Ret<F32>()  // du
                                  .Ret<F32>()  // ddelta
                                  .Ret<F32>()  // dA
                                  .Ret<F32>()  // dB, partial sums (parts, B, G, N, L)
                                  .Ret<F32>()  // dC, likewise
                                  .Ret<F32>()  // dD
                                  .Ret<F32>()  // dbias
                                  .Ret<F32>()  // dz
                                  .Attr<int64_t>("chunk")
                                  .Attr<bool>("softplus")
                                  .Attr<bool>("has_z"));

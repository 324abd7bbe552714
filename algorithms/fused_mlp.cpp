// FusedMLP's blocked forward and backward on the CPU (scarlib.algorithms.layers, model.linear=fused).
//
// Each thread of ATen's pool takes its own contiguous range of row blocks and walks every layer over one block
// before the next, so a block's activations stay in that core's cache (hidden layers in per-thread buffers; the
// copies backward reads are written with non-temporal stores) and every matrix product runs single-threaded
// on data the core already holds (no fork/join per product). The bias, the activation and, backward, the
// activation's derivative and the bias gradient are one pass each over a block, or, under ReLU next to a thin
// layer, part of that layer's loop. Weight gradients are accumulated per thread and summed in thread order, so
// results are deterministic for a given thread count.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#endif

#include <algorithm>
#include <cstdint>
#include <string>
#include <type_traits>
#include <vector>

// MKL's per-thread thread count (exported by torch's MKL builds; weak, so other BLAS builds link too): the products
// inside a block run on the calling thread, not on a nested team of their own.
extern "C" int MKL_Set_Num_Threads_Local(int) __attribute__((weak));

namespace {

// Single-threaded BLAS on this thread for the guard's lifetime.
struct SequentialBlas {
  int previous = 0;
  SequentialBlas() {
    if (MKL_Set_Num_Threads_Local) previous = MKL_Set_Num_Threads_Local(1);
  }
  ~SequentialBlas() {
    if (MKL_Set_Num_Threads_Local) MKL_Set_Num_Threads_Local(previous);
  }
};

enum Activation : int64_t { kRelu = 0, kTanh = 1 };

// FusedMLP's activation, by its model.activation name.
Activation activation_of(const std::string& name) {
  TORCH_CHECK(name == "relu" || name == "tanh", "fused MLP: activation must be 'relu' or 'tanh' (got '", name, "')");
  return name == "relu" ? kRelu : kTanh;
}

// out = act(out + bias) in place, row by row; tanh as 2·sigmoid(2x) − 1 (ATen's own sigmoid, vectorized).
template <typename T>
void bias_activation(at::Tensor& out, const at::Tensor& bias, Activation act) {
  const int64_t rows = out.size(0), width = out.size(1);
  T* o = out.data_ptr<T>();
  const T* b = bias.data_ptr<T>();
  if (act == kRelu) {
    for (int64_t r = 0; r < rows; ++r) {
      T* row = o + r * width;
      for (int64_t c = 0; c < width; ++c) row[c] = std::max(row[c] + b[c], T(0));
    }
  } else {
    for (int64_t r = 0; r < rows; ++r) {
      T* row = o + r * width;
      for (int64_t c = 0; c < width; ++c) row[c] = T(2) * (row[c] + b[c]);
    }
    out.sigmoid_().mul_(2).sub_(1);
  }
}

template <typename T>
void add_bias(at::Tensor& out, const at::Tensor& bias) {
  const int64_t rows = out.size(0), width = out.size(1);
  T* o = out.data_ptr<T>();
  const T* b = bias.data_ptr<T>();
  for (int64_t r = 0; r < rows; ++r) {
    T* row = o + r * width;
    for (int64_t c = 0; c < width; ++c) row[c] += b[c];
  }
}

// grad = grad · act'(out) in place (out: the layer's saved activated output), and bias_grad += its column sums.
template <typename T>
void activation_backward(at::Tensor& grad, const at::Tensor& out, T* bias_grad, Activation act) {
  const int64_t rows = grad.size(0), width = grad.size(1);
  T* g = grad.data_ptr<T>();
  const T* y = out.data_ptr<T>();
  const int64_t y_stride = out.stride(0);
  for (int64_t r = 0; r < rows; ++r) {
    T* grow = g + r * width;
    const T* yrow = y + r * y_stride;
    if (act == kRelu) {
      for (int64_t c = 0; c < width; ++c) {
        const T v = yrow[c] > T(0) ? grow[c] : T(0);
        grow[c] = v;
        bias_grad[c] += v;
      }
    } else {
      for (int64_t c = 0; c < width; ++c) {
        const T v = grow[c] * (T(1) - yrow[c] * yrow[c]);
        grow[c] = v;
        bias_grad[c] += v;
      }
    }
  }
}

template <typename T>
void column_sums(const at::Tensor& grad, T* sums) {
  const int64_t rows = grad.size(0), width = grad.size(1);
  const T* g = grad.data_ptr<T>();
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t c = 0; c < width; ++c) sums[c] += g[r * width + c];
}


// Thin products (a 10-wide observation in, a 9-wide output out) move more memory than they compute, and a
// general GEMM spends most of their time packing operands; these loops keep the thin side in registers. They
// are compiled for AVX2+FMA and used only where the CPU has both (float32 only); elsewhere at::mm runs.
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define SCARLIB_THIN_KERNELS 1
typedef float v8 __attribute__((vector_size(32), aligned(4)));
constexpr int64_t kMaxThin = 16;

// What thin_k_mm does with each output value as it leaves the registers: store it; add the bias and apply ReLU
// (forward); or, backward, keep it only where the layer's saved ReLU output y is positive and add it to the bias
// gradient. Fusing saves a pass over the [n, O] block, in the same per-element order as that pass.
enum class ThinEpilogue { kStore, kBiasRelu, kReluGrad };

// out[n, O] = a[n, K] @ b[K, O], O a multiple of 32, then the epilogue (with bias [O], or y [n, ldy] and
// bias_grad [O]).
// With saved (32-byte aligned rows), each stored vector is also streamed there (see save_streamed).
template <ThinEpilogue E>
__attribute__((target("avx2,fma"))) void thin_k_mm(const float* a, int64_t lda, const float* b, float* out,
                                                    int64_t ldo, int64_t n, int64_t K, int64_t O,
                                                    const float* bias = nullptr, const float* y = nullptr,
                                                    int64_t ldy = 0, float* bias_grad = nullptr,
                                                    float* saved = nullptr, int64_t ld_saved = 0) {
  for (int64_t r = 0; r < n; ++r) {
    const float* ar = a + r * lda;
    float* orow = out + r * ldo;
    for (int64_t c = 0; c < O; c += 32) {
      v8 s[4] = {};
      for (int64_t k = 0; k < K; ++k) {
        const v8 av = v8{} + ar[k];
        const float* bk = b + k * O + c;
        s[0] += av * *(const v8*)bk, s[1] += av * *(const v8*)(bk + 8);
        s[2] += av * *(const v8*)(bk + 16), s[3] += av * *(const v8*)(bk + 24);
      }
      for (int q = 0; q < 4; ++q) {
        if constexpr (E == ThinEpilogue::kBiasRelu) {
          const v8 v = s[q] + *(const v8*)(bias + c + 8 * q);
          s[q] = v < 0 ? 0 : v;  // std::max(v, 0) as bias_activation: a NaN stays NaN
        } else if constexpr (E == ThinEpilogue::kReluGrad) {
          s[q] = *(const v8*)(y + r * ldy + c + 8 * q) > 0 ? s[q] : 0;
          *(v8*)(bias_grad + c + 8 * q) += s[q];
        }
        *(v8*)(orow + c + 8 * q) = s[q];
        if (saved != nullptr) _mm256_stream_ps(saved + r * ld_saved + c + 8 * q, (__m256)s[q]);
      }
    }
  }
}

// acc[K, O] += a[n, K]^T @ b[n, O], O a multiple of 8. Rows go in tiles of 32 so that a tile of b (32 KB at
// O = 256) stays in L1 while each 8-column strip of it is summed into K register accumulators. (The broadcast
// is an explicit vbroadcastss: the vector-extension form `v8{} + a` compiled to a slower sequence, 2x here.)
// With kReluMask, b is a pre-activation gradient: each value is first kept only where the layer's saved ReLU
// output y [n, ldy] is positive (and stored back so masked), and bias_grad [O] gets the masked column sums.
template <int K, bool kReluMask = false>
__attribute__((target("avx2,fma"))) void thin_k_grad_t(const float* a, int64_t lda,
                                                        std::conditional_t<kReluMask, float*, const float*> b,
                                                        int64_t ldb,
                                                        float* acc, int64_t n, int64_t O, const float* y = nullptr,
                                                        int64_t ldy = 0, float* bias_grad = nullptr) {
  constexpr int64_t kTile = 32;
  for (int64_t r0 = 0; r0 < n; r0 += kTile) {
    const int64_t r1 = std::min(n, r0 + kTile);
    for (int64_t c = 0; c < O; c += 8) {
      __m256 s[K];
      __m256 bias_sum = _mm256_setzero_ps();
      for (int k = 0; k < K; ++k) s[k] = _mm256_setzero_ps();
      for (int64_t r = r0; r < r1; ++r) {
        __m256 bv = _mm256_loadu_ps(b + r * ldb + c);
        if constexpr (kReluMask) {
          const __m256 positive = _mm256_cmp_ps(_mm256_loadu_ps(y + r * ldy + c), _mm256_setzero_ps(), _CMP_GT_OQ);
          bv = _mm256_and_ps(bv, positive);
          _mm256_storeu_ps(b + r * ldb + c, bv);
          bias_sum = _mm256_add_ps(bias_sum, bv);
        }
        const float* ar = a + r * lda;
        for (int k = 0; k < K; ++k) s[k] = _mm256_fmadd_ps(_mm256_broadcast_ss(ar + k), bv, s[k]);
      }
      for (int k = 0; k < K; ++k)
        _mm256_storeu_ps(acc + k * O + c, _mm256_add_ps(_mm256_loadu_ps(acc + k * O + c), s[k]));
      if constexpr (kReluMask) _mm256_storeu_ps(bias_grad + c, _mm256_add_ps(_mm256_loadu_ps(bias_grad + c), bias_sum));
    }
  }
}

// R consecutive rows [r, r + R) of thin_out_grads at columns [c, c + 8): R independent chains for the input
// gradient share each load of w; s and bias_sum take the rows in order.
template <int K, int R>
__attribute__((target("avx2,fma"))) inline void thin_out_grad_rows(const float* g, int64_t ldg, const float* w,
                                                                    const float* h, int64_t ldh, float* next,
                                                                    int64_t ldn, int64_t O, int64_t r, int64_t c,
                                                                    __m256 (&s)[K], __m256& bias_sum) {
  __m256 hv[R], gx[R];
  for (int i = 0; i < R; ++i) {
    hv[i] = _mm256_loadu_ps(h + (r + i) * ldh + c);
    gx[i] = _mm256_setzero_ps();
  }
  for (int k = 0; k < K; ++k) {
    const __m256 wk = _mm256_loadu_ps(w + k * O + c);
    for (int i = 0; i < R; ++i) {
      const __m256 gk = _mm256_broadcast_ss(g + (r + i) * ldg + k);
      gx[i] = _mm256_fmadd_ps(gk, wk, gx[i]);
      s[k] = _mm256_fmadd_ps(gk, hv[i], s[k]);
    }
  }
  for (int i = 0; i < R; ++i) {
    gx[i] = _mm256_and_ps(gx[i], _mm256_cmp_ps(hv[i], _mm256_setzero_ps(), _CMP_GT_OQ));
    _mm256_storeu_ps(next + (r + i) * ldn + c, gx[i]);
    bias_sum = _mm256_add_ps(bias_sum, gx[i]);
  }
}

// Both backward products of a thin last layer under ReLU in one pass over its input h [n, O] (the previous
// layer's saved ReLU output), O a multiple of 8: next = (h > 0) · (g @ w) with bias_grad [O] += its column sums
// (thin_k_mm's kReluGrad), and acc [K, O] += g^T @ h (thin_k_grad_t). Each g value is broadcast once for both
// and h is read once, not twice; rows go two at a time. Same order of every sum as the two loops; for K <= 10
// (registers). h is the saved activation, read here first and from memory: a tile walks it column strip by
// column strip across 32 rows 1 KB apart, which the hardware prefetchers do not follow, so each tile prefetches
// its rows' lines kPrefetchTiles tiles ahead (MAPPO's actor backward, 20,000 rows: this loop's time summed over
// both threads 6.8 -> 5.2 ms).
constexpr int64_t kPrefetchTiles = 2;

template <int K>
__attribute__((target("avx2,fma"))) void thin_out_grads(const float* g, int64_t ldg, const float* w, const float* h,
                                                         int64_t ldh, float* next, int64_t ldn, float* bias_grad,
                                                         float* acc, int64_t n, int64_t O) {
  constexpr int64_t kTile = 32;
  for (int64_t r0 = 0; r0 < n; r0 += kTile) {
    const int64_t r1 = std::min(n, r0 + kTile);
    for (int64_t c = 0; c < O; c += 8) {
      __m256 s[K];
      for (int k = 0; k < K; ++k) s[k] = _mm256_setzero_ps();
      __m256 bias_sum = _mm256_loadu_ps(bias_grad + c);  // rows are added in order, as thin_k_mm adds them
      if ((c & 15) == 0)  // this line of each row two tiles on (h comes from memory: see kPrefetchTiles)
        for (int64_t p = r0 + kPrefetchTiles * kTile, p1 = std::min(n, p + kTile); p < p1; ++p)
          _mm_prefetch(reinterpret_cast<const char*>(h + p * ldh + c), _MM_HINT_T0);
      int64_t r = r0;
      for (; r + 2 <= r1; r += 2) thin_out_grad_rows<K, 2>(g, ldg, w, h, ldh, next, ldn, O, r, c, s, bias_sum);
      if (r < r1) thin_out_grad_rows<K, 1>(g, ldg, w, h, ldh, next, ldn, O, r, c, s, bias_sum);
      for (int k = 0; k < K; ++k)
        _mm256_storeu_ps(acc + k * O + c, _mm256_add_ps(_mm256_loadu_ps(acc + k * O + c), s[k]));
      _mm256_storeu_ps(bias_grad + c, bias_sum);
    }
  }
}

// out[n, N] = h[n, C] @ w[N, C]^T + bias, C a multiple of 8. With h_bias, h is the previous layer's product
// before its bias and ReLU: each chunk is activated (as bias_activation would) and stored to h_saved [n, ld_saved]
// (streamed, see save_streamed; or back into h where h_saved is h), then used.
template <int N>
__attribute__((target("avx2,fma"))) void thin_n_mm_t(const float* h, int64_t ldh, const float* w, const float* bias,
                                                      float* out, int64_t ldo, int64_t n, int64_t C,
                                                      const float* h_bias, float* h_saved, int64_t ld_saved) {
  const bool in_place = h_saved == h;
  for (int64_t r = 0; r < n; ++r) {
    v8 s[N];
    for (int j = 0; j < N; ++j) s[j] = v8{};
    const float* hr = h + r * ldh;
    float* sr = h_saved + r * ld_saved;
    for (int64_t c = 0; c < C; c += 8) {
      v8 hv = *(const v8*)(hr + c);
      if (h_bias != nullptr) {
        hv += *(const v8*)(h_bias + c);
        hv = hv < 0 ? 0 : hv;  // std::max(v, 0): a NaN stays NaN
        if (in_place)
          *(v8*)(sr + c) = hv;
        else
          _mm256_stream_ps(sr + c, (__m256)hv);
      }
      for (int j = 0; j < N; ++j) s[j] += hv * *(const v8*)(w + j * C + c);
    }
    for (int j = 0; j < N; ++j) {
      float t = 0;
      for (int e = 0; e < 8; ++e) t += s[j][e];
      out[r * ldo + j] = t + bias[j];
    }
  }
}

template <template <int> class F, typename... Args>
void by_width(int64_t width, Args... args) {
  switch (width) {
#define SCARLIB_CASE(W) \
  case W:               \
    F<W>::run(args...); \
    return;
    SCARLIB_CASE(1) SCARLIB_CASE(2) SCARLIB_CASE(3) SCARLIB_CASE(4) SCARLIB_CASE(5) SCARLIB_CASE(6)
    SCARLIB_CASE(7) SCARLIB_CASE(8) SCARLIB_CASE(9) SCARLIB_CASE(10) SCARLIB_CASE(11) SCARLIB_CASE(12)
    SCARLIB_CASE(13) SCARLIB_CASE(14) SCARLIB_CASE(15) SCARLIB_CASE(16)
#undef SCARLIB_CASE
  }
}
template <int K>
struct ThinGrad {
  static void run(const float* a, int64_t lda, const float* b, int64_t ldb, float* acc, int64_t n, int64_t O) {
    thin_k_grad_t<K>(a, lda, b, ldb, acc, n, O);
  }
};
template <int K>
struct ThinGradReluMask {
  static void run(const float* a, int64_t lda, float* b, int64_t ldb, float* acc, int64_t n, int64_t O,
                  const float* y, int64_t ldy, float* bias_grad) {
    thin_k_grad_t<K, true>(a, lda, b, ldb, acc, n, O, y, ldy, bias_grad);
  }
};
template <int K>
struct ThinOutGrads {
  static void run(const float* g, int64_t ldg, const float* w, const float* h, int64_t ldh, float* next, int64_t ldn,
                  float* bias_grad, float* acc, int64_t n, int64_t O) {
    thin_out_grads<K>(g, ldg, w, h, ldh, next, ldn, bias_grad, acc, n, O);
  }
};
template <int N>
struct ThinOut {
  static void run(const float* h, int64_t ldh, const float* w, const float* bias, float* out, int64_t ldo,
                  int64_t n, int64_t C, const float* h_bias, float* h_saved, int64_t ld_saved) {
    thin_n_mm_t<N>(h, ldh, w, bias, out, ldo, n, C, h_bias, h_saved, ld_saved);
  }
};

bool has_avx2_fma() {
  static const bool yes = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return yes;
}

// The forward keeps each hidden layer's block in a per-thread buffer that stays in cache for the next product,
// and writes the copy that backward reads (the saved activation) with non-temporal stores: that [rows, width]
// output is not in any cache, and an ordinary store would first read each of its lines from memory (measured:
// the 256-wide product of a 20,000-row forward, 15.5 -> 14.0 ms a thread). Rows must be 32-byte aligned.
bool can_save_streamed(const at::Tensor& saved) {
  return saved.scalar_type() == at::kFloat && has_avx2_fma() && saved.size(1) % 8 == 0 &&
         reinterpret_cast<uintptr_t>(saved.data_ptr()) % 32 == 0;
}

// h = max(h + bias, 0) in place (as bias_activation), and saved = h, streamed; [n, width], width % 8 == 0.
__attribute__((target("avx2"))) void bias_relu_save(float* h, int64_t ldh, const float* bias, float* saved,
                                                     int64_t ld_saved, int64_t n, int64_t width) {
  for (int64_t r = 0; r < n; ++r)
    for (int64_t c = 0; c < width; c += 8) {
      v8 v = *(const v8*)(h + r * ldh + c) + *(const v8*)(bias + c);
      v = v < 0 ? 0 : v;  // std::max(v, 0): a NaN stays NaN
      *(v8*)(h + r * ldh + c) = v;
      _mm256_stream_ps(saved + r * ld_saved + c, (__m256)v);
    }
}

// saved = h, streamed; [n, width], width % 8 == 0.
__attribute__((target("avx2"))) void save_streamed(const float* h, int64_t ldh, float* saved, int64_t ld_saved,
                                                    int64_t n, int64_t width) {
  for (int64_t r = 0; r < n; ++r)
    for (int64_t c = 0; c < width; c += 8) _mm256_stream_ps(saved + r * ld_saved + c, _mm256_loadu_ps(h + r * ldh + c));
}
#endif

// Which thin kernel, if any, computes a layer [out_features, in_features]'s products.
struct Thin {
  bool narrow_in = false;   // in <= 16, out % 32 == 0: forward x @ W.T and the transposed weight gradient
  bool narrow_out = false;  // out <= 16, in % 32 == 0: forward h @ W.T, the weight gradient and g @ W
};

Thin thin_of(const at::Tensor& w) {
  Thin t;
#ifdef SCARLIB_THIN_KERNELS
  if (w.scalar_type() == at::kFloat && has_avx2_fma()) {
    const int64_t out = w.size(0), in = w.size(1);
    t.narrow_in = in <= kMaxThin && out % 32 == 0;
    t.narrow_out = out <= kMaxThin && in % 32 == 0;
  }
#endif
  return t;
}

#ifdef SCARLIB_THIN_KERNELS
// dst[c, r] = src[r, c] for float32 [rows, cols], both multiples of 8: 8 x 8 tiles in registers, in 64 x 64
// blocks whose source and destination (16 KB each) stay in L1.
__attribute__((target("avx2"))) void transpose_8x8_tiles(const float* src, float* dst, int64_t rows, int64_t cols) {
  for (int64_t rb = 0; rb < rows; rb += 64)
    for (int64_t cb = 0; cb < cols; cb += 64)
      for (int64_t r = rb; r < std::min(rows, rb + 64); r += 8)
        for (int64_t c = cb; c < std::min(cols, cb + 64); c += 8) {
          const float* in = src + r * cols + c;
          const __m256 r0 = _mm256_loadu_ps(in), r1 = _mm256_loadu_ps(in + cols), r2 = _mm256_loadu_ps(in + 2 * cols),
                       r3 = _mm256_loadu_ps(in + 3 * cols), r4 = _mm256_loadu_ps(in + 4 * cols),
                       r5 = _mm256_loadu_ps(in + 5 * cols), r6 = _mm256_loadu_ps(in + 6 * cols),
                       r7 = _mm256_loadu_ps(in + 7 * cols);
          const __m256 t0 = _mm256_unpacklo_ps(r0, r1), t1 = _mm256_unpackhi_ps(r0, r1),
                       t2 = _mm256_unpacklo_ps(r2, r3), t3 = _mm256_unpackhi_ps(r2, r3),
                       t4 = _mm256_unpacklo_ps(r4, r5), t5 = _mm256_unpackhi_ps(r4, r5),
                       t6 = _mm256_unpacklo_ps(r6, r7), t7 = _mm256_unpackhi_ps(r6, r7);
          // columns (0 | 4), (1 | 5), (2 | 6), (3 | 7) of rows 0-3 (u) and 4-7 (w), one per 128-bit lane
          const __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xEE),
                       u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xEE),
                       w0 = _mm256_shuffle_ps(t4, t6, 0x44), w1 = _mm256_shuffle_ps(t4, t6, 0xEE),
                       w2 = _mm256_shuffle_ps(t5, t7, 0x44), w3 = _mm256_shuffle_ps(t5, t7, 0xEE);
          float* out = dst + c * rows + r;
          _mm256_storeu_ps(out, _mm256_permute2f128_ps(u0, w0, 0x20));
          _mm256_storeu_ps(out + rows, _mm256_permute2f128_ps(u1, w1, 0x20));
          _mm256_storeu_ps(out + 2 * rows, _mm256_permute2f128_ps(u2, w2, 0x20));
          _mm256_storeu_ps(out + 3 * rows, _mm256_permute2f128_ps(u3, w3, 0x20));
          _mm256_storeu_ps(out + 4 * rows, _mm256_permute2f128_ps(u0, w0, 0x31));
          _mm256_storeu_ps(out + 5 * rows, _mm256_permute2f128_ps(u1, w1, 0x31));
          _mm256_storeu_ps(out + 6 * rows, _mm256_permute2f128_ps(u2, w2, 0x31));
          _mm256_storeu_ps(out + 7 * rows, _mm256_permute2f128_ps(u3, w3, 0x31));
        }
}
#endif

// W.T laid out row-major. ATen's copy of a transposed view took 84 us for 256 x 256 (on the thread that starts
// the pass, while the others wait); the tiled one a fraction of that.
at::Tensor transposed(const at::Tensor& w) {
#ifdef SCARLIB_THIN_KERNELS
  if (w.scalar_type() == at::kFloat && has_avx2_fma() && w.is_contiguous() && w.size(0) % 8 == 0 &&
      w.size(1) % 8 == 0) {
    at::Tensor t = at::empty({w.size(1), w.size(0)}, w.options());
    transpose_8x8_tiles(w.data_ptr<float>(), t.data_ptr<float>(), w.size(0), w.size(1));
    return t;
  }
#endif
  return w.t().contiguous();
}

int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Rows per block: at most `block`, in a number of blocks that the threads share evenly (20,000 rows on two
// threads: 20 blocks of 1,000; a 400-row critic batch: two blocks of 200, not one of 400).
int64_t block_rows(int64_t rows, int64_t block) {
  const int64_t threads = at::get_num_threads();
  const int64_t per_thread = ceil_div(ceil_div(rows, threads), block);
  return std::max<int64_t>(1, ceil_div(rows, threads * per_thread));
}

int64_t blocks_of(int64_t rows, int64_t block) { return ceil_div(rows, block); }

}  // namespace

// Every layer's output [M, out_i], hidden ones activated.
std::vector<at::Tensor> fused_forward(const at::Tensor& x, const std::vector<at::Tensor>& weights,
                                      const std::vector<at::Tensor>& biases, const std::string& activation,
                                      int64_t block) {
  const Activation act = activation_of(activation);
  TORCH_CHECK(x.dim() == 2 && x.is_contiguous(), "fused_forward: x must be a contiguous 2-D tensor");
  const int64_t rows = x.size(0), depth = static_cast<int64_t>(weights.size());
  block = block_rows(rows, block);
  std::vector<at::Tensor> outs;
  for (const auto& w : weights) outs.push_back(at::empty({rows, w.size(0)}, x.options()));
  // W.T laid out row-major: the products read it faster than the transposed view (and the thin loops need it).
  std::vector<at::Tensor> weights_t;
  std::vector<Thin> thin;
  for (int64_t i = 0; i < depth; ++i) {
    thin.push_back(thin_of(weights[i]));
    const bool reads_w = thin[i].narrow_out && i + 1 == depth;  // the thin last layer's loop reads W itself
    weights_t.push_back(reads_w ? at::Tensor() : transposed(weights[i]));
  }
  // Hidden layers computed in per-thread cache-resident buffers, their saved copies streamed (can_save_streamed).
  bool streamed = depth > 1;
#ifdef SCARLIB_THIN_KERNELS
  for (int64_t i = 0; i + 1 < depth; ++i) streamed = streamed && can_save_streamed(outs[i]);
#else
  streamed = false;
#endif
  int64_t widest_hidden = 0;
  for (int64_t i = 0; i + 1 < depth; ++i) widest_hidden = std::max(widest_hidden, weights[i].size(0));
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "fused_forward", [&] {
    at::parallel_for(0, blocks_of(rows, block), 1, [&](int64_t first, int64_t last) {
      SequentialBlas sequential;
      at::AutoDispatchBelowADInplaceOrView below_autograd;  // pool threads have grad mode on
      // layer i writes buffers[i % 2] while it reads layer i - 1's
      at::Tensor buffers[2];
      if (streamed)
        for (auto& buffer : buffers) buffer = at::empty({block, widest_hidden}, x.options());
      for (int64_t blk = first; blk < last; ++blk) {
        const int64_t start = blk * block, n = std::min(block, rows - start);
        at::Tensor inp = x.narrow(0, start, n);
        // set where the thin last layer activates its input as it reads it, and saves it to pending_saved
        [[maybe_unused]] const float* pending_bias = nullptr;
        at::Tensor pending_saved;
        for (int64_t i = 0; i < depth; ++i) {
          const at::Tensor saved = outs[i].narrow(0, start, n);
          const bool via_buffer = streamed && i + 1 < depth;
          at::Tensor out = via_buffer
                               ? at::from_blob(buffers[i % 2].data_ptr<scalar_t>(), {n, saved.size(1)}, x.options())
                               : saved;
#ifdef SCARLIB_THIN_KERNELS
          if (thin[i].narrow_in && act == kRelu && i + 1 < depth) {
            thin_k_mm<ThinEpilogue::kBiasRelu>(inp.data_ptr<float>(), inp.stride(0), weights_t[i].data_ptr<float>(),
                                               out.data_ptr<float>(), out.stride(0), n, inp.size(1), out.size(1),
                                               biases[i].data_ptr<float>(), nullptr, 0, nullptr,
                                               via_buffer ? saved.data_ptr<float>() : nullptr, saved.stride(0));
            inp = out;
            continue;
          } else if (thin[i].narrow_in) {
            thin_k_mm<ThinEpilogue::kStore>(inp.data_ptr<float>(), inp.stride(0), weights_t[i].data_ptr<float>(),
                                            out.data_ptr<float>(), out.stride(0), n, inp.size(1), out.size(1));
          } else if (thin[i].narrow_out && i + 1 == depth) {
            float* h_saved = pending_bias != nullptr ? pending_saved.data_ptr<float>() : inp.data_ptr<float>();
            by_width<ThinOut>(out.size(1), inp.data_ptr<float>(), inp.stride(0), weights[i].data_ptr<float>(),
                              biases[i].data_ptr<float>(), out.data_ptr<float>(), out.stride(0), n, inp.size(1),
                              pending_bias, h_saved, pending_bias != nullptr ? pending_saved.stride(0) : inp.stride(0));
            inp = out;
            continue;
          } else
#endif
            at::mm_out(out, inp, weights_t[i]);
#ifdef SCARLIB_THIN_KERNELS
          if (act == kRelu && i + 2 == depth && thin[i + 1].narrow_out) {  // saves a pass over the block
            pending_bias = biases[i].data_ptr<float>();
            pending_saved = saved;
            inp = out;
            continue;
          }
          if (via_buffer && act == kRelu) {
            bias_relu_save(out.data_ptr<float>(), out.stride(0), biases[i].data_ptr<float>(), saved.data_ptr<float>(),
                           saved.stride(0), n, out.size(1));
            inp = out;
            continue;
          }
#endif
          if (i + 1 < depth)
            bias_activation<scalar_t>(out, biases[i], act);
          else
            add_bias<scalar_t>(out, biases[i]);
#ifdef SCARLIB_THIN_KERNELS
          if (via_buffer)
            save_streamed(out.data_ptr<float>(), out.stride(0), saved.data_ptr<float>(), saved.stride(0), n,
                          out.size(1));
#endif
          inp = out;
        }
      }
#ifdef SCARLIB_THIN_KERNELS
      if (streamed) _mm_sfence();  // the streamed stores are visible to whichever thread runs backward
#endif
    });
  });
  return outs;
}

// [grad_x (undefined unless need_grad_x), grad_w_0, grad_b_0, grad_w_1, ...] of the fused MLP.
std::vector<at::Tensor> fused_backward(const at::Tensor& grad_out, const at::Tensor& x,
                                       const std::vector<at::Tensor>& weights, const std::vector<at::Tensor>& hidden,
                                       const std::string& activation, bool need_grad_x, int64_t block) {
  const Activation act = activation_of(activation);
  const at::Tensor grad = grad_out.contiguous();
  const int64_t rows = x.size(0), depth = static_cast<int64_t>(weights.size());
  const int64_t threads = at::get_num_threads();
  block = block_rows(rows, block);
  int64_t widest = 0;
  for (const auto& w : weights) widest = std::max(widest, w.size(1));
  // A widening layer's weight gradient is accumulated transposed: (x.T @ grad) is the fast GEMM layout.
  std::vector<bool> widening;
  std::vector<Thin> thin;
  for (const auto& w : weights) {
    widening.push_back(w.size(1) < w.size(0));
    thin.push_back(thin_of(w));
  }
  // accumulators [thread][layer]
  std::vector<std::vector<at::Tensor>> grad_w(threads), grad_b(threads);
  for (int64_t t = 0; t < threads; ++t)
    for (int64_t i = 0; i < depth; ++i) {
      const auto& w = weights[i];
      grad_w[t].push_back(widening[i] ? at::zeros({w.size(1), w.size(0)}, x.options()) : at::zeros_like(w));
      grad_b[t].push_back(at::zeros({w.size(0)}, x.options()));
    }
  at::Tensor grad_x = need_grad_x ? at::empty_like(x) : at::Tensor();
  // A thin first layer under ReLU whose output feeds a product: its loop applies the ReLU mask to the gradient
  // it reads (and stores it back masked, for grad_x) and sums the bias gradient, saving a pass over the block.
  // Not when the next layer is the thin last one: that layer's g @ W loop already applies the mask.
  bool mask_in_first_layer = false;
  // A thin layer after another under ReLU, with at most 10 outputs: one loop for both its products
  // (thin_out_grads).
  std::vector<bool> both_out_grads(depth, false);
#ifdef SCARLIB_THIN_KERNELS
  mask_in_first_layer = depth > 1 && act == kRelu && thin[0].narrow_in && widening[0] && !thin[1].narrow_out;
  for (int64_t i = 1; i < depth; ++i) both_out_grads[i] = thin[i].narrow_out && act == kRelu && weights[i].size(0) <= 10;
#endif
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "fused_backward", [&] {
    at::parallel_for(0, blocks_of(rows, block), 1, [&](int64_t first, int64_t last) {
      const int64_t tid = at::get_thread_num();
      SequentialBlas sequential;
      at::AutoDispatchBelowADInplaceOrView below_autograd;  // pool threads have grad mode on
      at::Tensor buffers[2] = {at::empty({block, widest}, x.options()), at::empty({block, widest}, x.options())};
      for (int64_t blk = first; blk < last; ++blk) {
        const int64_t start = blk * block, n = std::min(block, rows - start);
        at::Tensor g = grad.narrow(0, start, n);
        column_sums<scalar_t>(g, grad_b[tid][depth - 1].data_ptr<scalar_t>());
        for (int64_t i = depth - 1; i >= 0; --i) {
          const at::Tensor inp = i > 0 ? hidden[i - 1].narrow(0, start, n) : x.narrow(0, start, n);
          // The input gradient and the activation's derivative first: that pass streams the saved activation
          // in from memory in order, and the weight-gradient product below then finds it in cache.
          at::Tensor next;
          if (i > 0) {
            // a dense [n, in_i] view of the buffer (a narrowed width would not be contiguous)
            next = at::from_blob(buffers[i % 2].data_ptr<scalar_t>(), {n, weights[i].size(1)}, x.options());
#ifdef SCARLIB_THIN_KERNELS
            if (both_out_grads[i]) {
              by_width<ThinOutGrads>(g.size(1), g.data_ptr<float>(), g.stride(0), weights[i].data_ptr<float>(),
                                     inp.data_ptr<float>(), inp.stride(0), next.data_ptr<float>(), next.stride(0),
                                     grad_b[tid][i - 1].data_ptr<float>(), grad_w[tid][i].data_ptr<float>(), n,
                                     inp.size(1));
            } else if (thin[i].narrow_out && act == kRelu) {
              thin_k_mm<ThinEpilogue::kReluGrad>(g.data_ptr<float>(), g.stride(0), weights[i].data_ptr<float>(),
                                                 next.data_ptr<float>(), next.stride(0), n, g.size(1), next.size(1),
                                                 nullptr, inp.data_ptr<float>(), inp.stride(0),
                                                 grad_b[tid][i - 1].data_ptr<float>());
            } else if (thin[i].narrow_out) {
              thin_k_mm<ThinEpilogue::kStore>(g.data_ptr<float>(), g.stride(0), weights[i].data_ptr<float>(),
                                              next.data_ptr<float>(), next.stride(0), n, g.size(1), next.size(1));
              activation_backward<scalar_t>(next, inp, grad_b[tid][i - 1].data_ptr<scalar_t>(), act);
            } else
#endif
            {
              at::mm_out(next, g, weights[i]);
              // The first layer's thin weight-gradient loop masks this gradient and sums its bias gradient.
              if (!mask_in_first_layer || i != 1)
                activation_backward<scalar_t>(next, inp, grad_b[tid][i - 1].data_ptr<scalar_t>(), act);
            }
          }
#ifdef SCARLIB_THIN_KERNELS
          if (i == 0 && mask_in_first_layer)
            by_width<ThinGradReluMask>(inp.size(1), inp.data_ptr<float>(), inp.stride(0), g.data_ptr<float>(),
                                       g.stride(0), grad_w[tid][0].data_ptr<float>(), n, g.size(1),
                                       hidden[0].narrow(0, start, n).data_ptr<float>(), hidden[0].stride(0),
                                       grad_b[tid][0].data_ptr<float>());
          else if (thin[i].narrow_in && widening[i])
            by_width<ThinGrad>(inp.size(1), inp.data_ptr<float>(), inp.stride(0), g.data_ptr<float>(), g.stride(0),
                               grad_w[tid][i].data_ptr<float>(), n, g.size(1));
          else if (both_out_grads[i]) {
            // its weight gradient came with the input gradient (thin_out_grads, above)
          } else if (thin[i].narrow_out)
            by_width<ThinGrad>(g.size(1), g.data_ptr<float>(), g.stride(0), inp.data_ptr<float>(), inp.stride(0),
                               grad_w[tid][i].data_ptr<float>(), n, inp.size(1));
          else
#endif
          if (widening[i])
            grad_w[tid][i].addmm_(inp.t(), g);
          else
            grad_w[tid][i].addmm_(g.t(), inp);
          if (i > 0) {
            g = next;
          } else if (need_grad_x) {
            at::Tensor out = grad_x.narrow(0, start, n);
            at::mm_out(out, g, weights[0]);
          }
        }
      }
    });
  });
  std::vector<at::Tensor> result{grad_x};
  for (int64_t i = 0; i < depth; ++i) {
    at::Tensor w = grad_w[0][i], b = grad_b[0][i];
    for (int64_t t = 1; t < threads; ++t) {
      w.add_(grad_w[t][i]);
      b.add_(grad_b[t][i]);
    }
    result.push_back(widening[i] ? w.t() : w);
    result.push_back(b);
  }
  return result;
}

// The policy head's compiled pass, built into the same module (fused_categorical.cpp).
void bind_categorical(pybind11::module_& m);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  bind_categorical(m);
  m.def("forward", &fused_forward, "FusedMLP forward: every layer's output");
  m.def("backward", &fused_backward, "FusedMLP backward: grad_x, then each layer's weight and bias gradient");
}

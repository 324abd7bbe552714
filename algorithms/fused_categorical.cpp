// The categorical policy head's compiled pass (scarlib.algorithms.distributions.Categorical, model.linear=fused):
// log-probabilities and entropy of [rows, actions] logits in one pass forward and one backward, and the taken
// actions' log-probabilities.
//
// Why: ATen's log_softmax walks a row at a time, and with 8 or 9 actions most of its time goes to each row's
// partial vectors; the entropy's product, sum and their backward are five more passes. Here 8 rows at a time
// are transposed so that each vector lane is a row: the max, the exponentials, the sums and the entropy are
// then plain vector arithmetic. The AVX2 path needs AVX2+FMA (float32); elsewhere a scalar loop computes the
// same formulas.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#define SCARLIB_CATEGORICAL_AVX2 1
#endif

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <vector>

namespace {

// The entropy multiplies each log-probability by its probability; a masked action (-inf) must contribute 0,
// so the log-probability is clamped to the lowest finite float first, as torch's Categorical does.
constexpr float kLowest = -FLT_MAX;
// Rows a thread takes at least: below this the pool's fork and join cost more than the rows.
constexpr int64_t kGrainRows = 512;

void forward_scalar(const float* x, float* lp, float* h, int64_t begin, int64_t end, int64_t width) {
  for (int64_t r = begin; r < end; ++r) {
    const float* in = x + r * width;
    float* out = lp + r * width;
    float m = in[0];
    for (int64_t c = 1; c < width; ++c) m = std::max(m, in[c]);
    float s = 0.f;
    for (int64_t c = 0; c < width; ++c) s += std::exp(in[c] - m);
    const float ls = std::log(s);
    float ent = 0.f;
    for (int64_t c = 0; c < width; ++c) {
      out[c] = in[c] - m - ls;
      ent -= std::exp(out[c]) * std::max(out[c], kLowest);
    }
    h[r] = ent;
  }
}

// d/dx_k of (sum_j g_j lp_j + gh H) = g_k - p_k sum_j g_j - p_k gh (lp_k + H), with lp_k clamped as in the entropy.
void backward_scalar(const float* g, const float* gh, const float* lp, const float* h, float* gx, int64_t begin,
                     int64_t end, int64_t width) {
  for (int64_t r = begin; r < end; ++r) {
    const float* l = lp + r * width;
    float s = 0.f;
    if (g)
      for (int64_t c = 0; c < width; ++c) s += g[r * width + c];
    const float ghr = gh ? gh[r] : 0.f;
    for (int64_t c = 0; c < width; ++c) {
      const float p = std::exp(l[c]);
      // p gh first: a masked action's p = 0 then zeroes the clamped -FLT_MAX, which gh * (lp + H) would overflow
      gx[r * width + c] = (g ? g[r * width + c] : 0.f) - p * s - (p * ghr) * (std::max(l[c], kLowest) + h[r]);
    }
  }
}

#ifdef SCARLIB_CATEGORICAL_AVX2
constexpr int64_t kLanes = 8;
// A tile's columns live on the stack; wider heads take the scalar loop.
constexpr int64_t kMaxAvx2Width = 64;

bool has_avx2_fma() {
  static const bool yes = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return yes;
}

// e^x: Cephes' degree-6 polynomial of x - n ln 2 times 2^n (within ~2 ulp); 0 below -87.3, -inf included.
__attribute__((target("avx2,fma"))) inline __m256 exp_ps(__m256 x) {
  const __m256 low = _mm256_set1_ps(-87.33654f);
  const __m256 underflow = _mm256_cmp_ps(x, low, _CMP_LT_OQ);
  x = _mm256_min_ps(_mm256_max_ps(x, low), _mm256_set1_ps(88.37626f));
  const __m256 n =
      _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  x = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  x = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), x);
  __m256 y = _mm256_set1_ps(1.9875691500e-4f);
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_fmadd_ps(y, _mm256_mul_ps(x, x), _mm256_add_ps(x, _mm256_set1_ps(1.f)));
  const __m256i pow2n = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_andnot_ps(underflow, _mm256_mul_ps(y, _mm256_castsi256_ps(pow2n)));
}

// log s for s in [1, width] (a sum of exponentials, the largest 1): exponent and mantissa m in [sqrt(1/2), sqrt(2)),
// log(m) from Cephes' degree-8 polynomial of m - 1.
__attribute__((target("avx2,fma"))) inline __m256 log_ps(__m256 s) {
  const __m256i bits = _mm256_castps_si256(s);
  __m256 e = _mm256_cvtepi32_ps(_mm256_sub_epi32(_mm256_srli_epi32(bits, 23), _mm256_set1_epi32(127)));
  __m256 m = _mm256_castsi256_ps(
      _mm256_or_si256(_mm256_and_si256(bits, _mm256_set1_epi32(0x007FFFFF)), _mm256_set1_epi32(0x3F800000)));
  const __m256 big = _mm256_cmp_ps(m, _mm256_set1_ps(1.41421356237f), _CMP_GT_OQ);
  m = _mm256_blendv_ps(m, _mm256_mul_ps(m, _mm256_set1_ps(0.5f)), big);
  e = _mm256_add_ps(e, _mm256_and_ps(big, _mm256_set1_ps(1.f)));
  const __m256 x = _mm256_sub_ps(m, _mm256_set1_ps(1.f));
  __m256 y = _mm256_set1_ps(7.0376836292e-2f);
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(-1.1514610310e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.1676998740e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(-1.2420140846e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.4249322787e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(-1.6668057665e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(2.0000714765e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(-2.4999993993e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(3.3333331174e-1f));
  const __m256 x2 = _mm256_mul_ps(x, x);
  y = _mm256_mul_ps(_mm256_mul_ps(y, x), x2);
  y = _mm256_fnmadd_ps(x2, _mm256_set1_ps(0.5f), y);
  return _mm256_fmadd_ps(e, _mm256_set1_ps(0.693147180559945f), _mm256_add_ps(x, y));
}

// v[0..8) rows of 8 -> columns of 8, in registers.
__attribute__((target("avx2"))) inline void transpose8(__m256* v) {
  const __m256 t0 = _mm256_unpacklo_ps(v[0], v[1]), t1 = _mm256_unpackhi_ps(v[0], v[1]),
               t2 = _mm256_unpacklo_ps(v[2], v[3]), t3 = _mm256_unpackhi_ps(v[2], v[3]),
               t4 = _mm256_unpacklo_ps(v[4], v[5]), t5 = _mm256_unpackhi_ps(v[4], v[5]),
               t6 = _mm256_unpacklo_ps(v[6], v[7]), t7 = _mm256_unpackhi_ps(v[6], v[7]);
  const __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xEE),
               u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xEE),
               w0 = _mm256_shuffle_ps(t4, t6, 0x44), w1 = _mm256_shuffle_ps(t4, t6, 0xEE),
               w2 = _mm256_shuffle_ps(t5, t7, 0x44), w3 = _mm256_shuffle_ps(t5, t7, 0xEE);
  v[0] = _mm256_permute2f128_ps(u0, w0, 0x20);
  v[1] = _mm256_permute2f128_ps(u1, w1, 0x20);
  v[2] = _mm256_permute2f128_ps(u2, w2, 0x20);
  v[3] = _mm256_permute2f128_ps(u3, w3, 0x20);
  v[4] = _mm256_permute2f128_ps(u0, w0, 0x31);
  v[5] = _mm256_permute2f128_ps(u1, w1, 0x31);
  v[6] = _mm256_permute2f128_ps(u2, w2, 0x31);
  v[7] = _mm256_permute2f128_ps(u3, w3, 0x31);
}

// A tile: 8 rows of x [rows, width] as `width` column vectors (lane i = row r0 + i). Eight actions are one 8 x 8
// transpose in registers; other widths gather each column (strided loads, no scalar stores read back as a vector,
// which would stall store-to-load forwarding).
__attribute__((target("avx2,fma"))) inline void load_tile(const float* x, int64_t width, int64_t r0, __m256* col) {
  const float* base = x + r0 * width;
  if (width == kLanes) {
    for (int64_t i = 0; i < kLanes; ++i) col[i] = _mm256_loadu_ps(base + i * width);
    transpose8(col);
    return;
  }
  const __m256i idx = _mm256_mullo_epi32(_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_epi32((int)width));
  for (int64_t c = 0; c < width; ++c) col[c] = _mm256_i32gather_ps(base + c, idx, 4);
}

// The inverse of load_tile; `col` is clobbered.
__attribute__((target("avx2,fma"))) inline void store_tile(__m256* col, float* y, int64_t width, int64_t r0,
                                                           float* scratch) {
  float* base = y + r0 * width;
  if (width == kLanes) {
    transpose8(col);
    for (int64_t i = 0; i < kLanes; ++i) _mm256_storeu_ps(base + i * width, col[i]);
    return;
  }
  for (int64_t c = 0; c < width; ++c) _mm256_storeu_ps(scratch + c * kLanes, col[c]);
  for (int64_t i = 0; i < kLanes; ++i)
    for (int64_t c = 0; c < width; ++c) base[i * width + c] = scratch[c * kLanes + i];
}

// Rows [begin, end), a multiple of 8 of them.
__attribute__((target("avx2,fma"))) void forward_avx2(const float* x, float* lp, float* h, int64_t begin, int64_t end,
                                                      int64_t width) {
  __m256 col[kMaxAvx2Width], ex[kMaxAvx2Width];
  alignas(32) float scratch[kMaxAvx2Width * kLanes];
  const __m256 lowest = _mm256_set1_ps(kLowest), one = _mm256_set1_ps(1.f);
  for (int64_t r0 = begin; r0 < end; r0 += kLanes) {
    load_tile(x, width, r0, col);
    __m256 m = col[0];
    for (int64_t c = 1; c < width; ++c) m = _mm256_max_ps(m, col[c]);
    __m256 s = _mm256_setzero_ps();
    for (int64_t c = 0; c < width; ++c) {
      col[c] = _mm256_sub_ps(col[c], m);
      ex[c] = exp_ps(col[c]);
      s = _mm256_add_ps(s, ex[c]);
    }
    const __m256 ls = log_ps(s), inv = _mm256_div_ps(one, s);
    __m256 ent = _mm256_setzero_ps();
    for (int64_t c = 0; c < width; ++c) {
      col[c] = _mm256_sub_ps(col[c], ls);
      ent = _mm256_fnmadd_ps(_mm256_mul_ps(ex[c], inv), _mm256_max_ps(col[c], lowest), ent);
    }
    _mm256_storeu_ps(h + r0, ent);
    store_tile(col, lp, width, r0, scratch);
  }
}

__attribute__((target("avx2,fma"))) void backward_avx2(const float* g, const float* gh, const float* lp,
                                                       const float* h, float* gx, int64_t begin, int64_t end,
                                                       int64_t width) {
  __m256 l[kMaxAvx2Width], gc[kMaxAvx2Width];
  alignas(32) float scratch[kMaxAvx2Width * kLanes];
  const __m256 lowest = _mm256_set1_ps(kLowest);
  for (int64_t r0 = begin; r0 < end; r0 += kLanes) {
    load_tile(lp, width, r0, l);
    __m256 s = _mm256_setzero_ps();
    if (g) {
      load_tile(g, width, r0, gc);
      for (int64_t c = 0; c < width; ++c) s = _mm256_add_ps(s, gc[c]);
    } else {
      for (int64_t c = 0; c < width; ++c) gc[c] = _mm256_setzero_ps();
    }
    const __m256 hr = _mm256_loadu_ps(h + r0), ghr = gh ? _mm256_loadu_ps(gh + r0) : _mm256_setzero_ps();
    for (int64_t c = 0; c < width; ++c) {
      const __m256 p = exp_ps(l[c]);
      gc[c] = _mm256_fnmadd_ps(p, s, gc[c]);
      gc[c] = _mm256_fnmadd_ps(_mm256_mul_ps(p, ghr), _mm256_add_ps(_mm256_max_ps(l[c], lowest), hr), gc[c]);
    }
    store_tile(gc, gx, width, r0, scratch);
  }
}
#endif

// Rows [begin, end): whole tiles on the AVX2 path where the CPU has it, the rest (and every row elsewhere) scalar.
template <typename Avx2, typename Scalar>
void split_rows(int64_t begin, int64_t end, int64_t width, const Avx2& avx2, const Scalar& scalar) {
  int64_t tiled = begin;
#ifdef SCARLIB_CATEGORICAL_AVX2
  if (has_avx2_fma() && width <= kMaxAvx2Width) {
    tiled = begin + (end - begin) / kLanes * kLanes;
    if (tiled > begin) avx2(begin, tiled);
  }
#endif
  if (tiled < end) scalar(tiled, end);
}

void check_logits(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == at::kFloat && t.dim() == 2 && t.is_contiguous(),
              "compiled categorical: ", name, " must be a contiguous 2-D float32 CPU tensor");
}

}  // namespace

// (log_softmax(logits, -1), entropy) of [rows, actions] logits.
std::vector<at::Tensor> categorical_forward(const at::Tensor& logits) {
  check_logits(logits, "logits");
  const int64_t rows = logits.size(0), width = logits.size(1);
  TORCH_CHECK(width > 0, "compiled categorical: no actions");
  at::Tensor lp = at::empty_like(logits), h = at::empty({rows}, logits.options());
  const float* x = logits.data_ptr<float>();
  float *lpp = lp.data_ptr<float>(), *hp = h.data_ptr<float>();
  at::parallel_for(0, rows, kGrainRows, [&](int64_t begin, int64_t end) {
    split_rows(
        begin, end, width,
        [&](int64_t b, int64_t e) {
#ifdef SCARLIB_CATEGORICAL_AVX2
          forward_avx2(x, lpp, hp, b, e, width);
#endif
        },
        [&](int64_t b, int64_t e) { forward_scalar(x, lpp, hp, b, e, width); });
  });
  return {lp, h};
}

// The logits' gradient from the log-probabilities' gradient and the entropy's (either may be absent).
at::Tensor categorical_backward(const c10::optional<at::Tensor>& grad_log_p, const c10::optional<at::Tensor>& grad_h,
                                const at::Tensor& log_p, const at::Tensor& entropy) {
  check_logits(log_p, "log_p");
  const int64_t rows = log_p.size(0), width = log_p.size(1);
  at::Tensor g = grad_log_p.has_value() ? grad_log_p->contiguous() : at::Tensor();
  at::Tensor gh = grad_h.has_value() ? grad_h->contiguous() : at::Tensor();
  TORCH_CHECK(!g.defined() || g.sizes() == log_p.sizes(), "compiled categorical: gradient of log_p has the wrong shape");
  TORCH_CHECK(!gh.defined() || gh.numel() == rows, "compiled categorical: gradient of the entropy has the wrong shape");
  at::Tensor gx = at::empty_like(log_p);
  const float* gp = g.defined() ? g.data_ptr<float>() : nullptr;
  const float* ghp = gh.defined() ? gh.data_ptr<float>() : nullptr;
  const float *lpp = log_p.data_ptr<float>(), *hp = entropy.data_ptr<float>();
  float* gxp = gx.data_ptr<float>();
  at::parallel_for(0, rows, kGrainRows, [&](int64_t begin, int64_t end) {
    split_rows(
        begin, end, width,
        [&](int64_t b, int64_t e) {
#ifdef SCARLIB_CATEGORICAL_AVX2
          backward_avx2(gp, ghp, lpp, hp, gxp, b, e, width);
#endif
        },
        [&](int64_t b, int64_t e) { backward_scalar(gp, ghp, lpp, hp, gxp, b, e, width); });
  });
  return gx;
}

// log_p[r, action[r]]: the taken actions' log-probabilities (ATen's gather, and its backward's zero-filled scatter,
// are general kernels: ~0.3 ms of the pair for 20,000 rows, against a few tens of us here).
at::Tensor categorical_log_prob(const at::Tensor& log_p, const at::Tensor& action) {
  check_logits(log_p, "log_p");
  const int64_t rows = log_p.size(0), width = log_p.size(1);
  const at::Tensor a = action.to(at::kLong).contiguous();
  TORCH_CHECK(a.numel() == rows, "compiled categorical: one action a row");
  at::Tensor out = at::empty({rows}, log_p.options());
  const float* lp = log_p.data_ptr<float>();
  const int64_t* ap = a.data_ptr<int64_t>();
  float* o = out.data_ptr<float>();
  for (int64_t r = 0; r < rows; ++r) {
    TORCH_CHECK(ap[r] >= 0 && ap[r] < width, "compiled categorical: action ", ap[r], " out of range [0, ", width, ")");
    o[r] = lp[r * width + ap[r]];
  }
  return out;
}

// The log-probabilities' gradient of categorical_log_prob: grad[r] at action[r], 0 elsewhere.
at::Tensor categorical_log_prob_backward(const at::Tensor& grad, const at::Tensor& action, int64_t width) {
  const at::Tensor g = grad.contiguous(), a = action.to(at::kLong).contiguous();
  const int64_t rows = a.numel();
  at::Tensor out = at::zeros({rows, width}, g.options());
  const float* gp = g.data_ptr<float>();
  const int64_t* ap = a.data_ptr<int64_t>();
  float* o = out.data_ptr<float>();
  for (int64_t r = 0; r < rows; ++r) o[r * width + ap[r]] = gp[r];
  return out;
}

void bind_categorical(pybind11::module_& m) {
  m.def("categorical_forward", &categorical_forward, "log-probabilities and entropy of [rows, actions] logits");
  m.def("categorical_backward", &categorical_backward, "the logits' gradient of categorical_forward");
  m.def("categorical_log_prob", &categorical_log_prob, "the taken actions' log-probabilities");
  m.def("categorical_log_prob_backward", &categorical_log_prob_backward, "the gradient of categorical_log_prob");
}

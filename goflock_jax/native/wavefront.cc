// Native CPU kernels of the planner's loops (XLA FFI custom calls), each the twin of a JAX
// function, with the same results bit for bit (goflock_jax/tests/test_native.py):
//
//   GoflockSweepToFixedPoint  grid_astar.sweep_to_fixed_point (wavefront slab sweeps)
//   GoflockDescendPath        grid_astar.descend_path
//   GoflockDescentSteps       grid_astar.descent_steps (each cell's step of the descent)
//   GoflockDescendPathSteps   grid_astar.descend_path by those steps
//   GoflockFirstHidden        grid_astar.line_of_sight, in order until one is hidden
//   GoflockFirstHiddenClear   the same, walking the segments by a clearance grid (below)
//   GoflockClearance          grid_astar.chessboard_clearance
//   GoflockDilateCube3        depth_perception._dilate_cube3
//   GoflockNearestVoxels      occupancy._nearest_voxels
//   GoflockRasterize          geometry.rasterize of boxes and cylinders (no FMA: see there)
//   GoflockNearestSample      the sample of a segment nearest the obstacles (idem)
//   GoflockFlockNeighbours    apf.flock_neighbours (each agent's k nearest, first on ties)
//
// Leading dims of every input are a batch (vmap), each element handled on its own (the path
// descent and line of sight broadcast inputs that the vmap does not batch: see Broadcast). XLA's CPU
// code runs these sequential loops as scalar code (~2.3 ns per cell and sweep step); here only
// the loops are compiled ahead, the arithmetic is the JAX code's.
//
// The sweeps: start from where(free, min(seed, init), inf), optionally test it with one
// 26-neighbour Jacobi relaxation, then repeat {slab-sweep round, Jacobi test} until the test
// changes nothing or max_rounds rounds have run. Every cell value is computed from the same
// operands with the same float32 additions (1, sqrt 2, sqrt 3) and minima as the JAX code
// (min(a, b) + c == min(a + c, b + c) exactly: rounding is monotone).
//   Inputs  free  bool[..., X, Y, Z]   seed, init  f32[..., X, Y, Z]   check_init  bool[...]
//   Attr    max_rounds  int32
//   Outputs dist  f32[..., X, Y, Z]    converged  bool[...]            rounds  int32[...]

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#ifdef GOFLOCK_TARGET_CLONES
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr float kSqrt2 = static_cast<float>(1.4142135623730951);  // == jnp.float32(math.sqrt(2))
constexpr float kSqrt3 = static_cast<float>(1.7320508075688772);

struct Grid {
  int64_t nx, ny, nz;
};

// A buffer's trailing [X, Y, Z] grid, its cell count and its batch (the product of the
// leading dims, which vmap adds).
struct Batched {
  Grid g;
  int64_t n, batch;
};

template <typename Buf>
bool batched_grid(const Buf& buf, Batched* out) {
  const auto dims = buf.dimensions();
  const size_t nd = dims.size();
  if (nd < 3) return false;
  out->g = Grid{dims[nd - 3], dims[nd - 2], dims[nd - 1]};
  out->n = out->g.nx * out->g.ny * out->g.nz;
  out->batch = out->n > 0 ? static_cast<int64_t>(buf.element_count()) / out->n : 0;
  return true;
}

// The leading (batch) dims of a buffer, without its `trailing` per-element dims. Under
// vmap_method="expand_dims" an input that a vmap does not batch gets a leading dim of size 1
// instead of a copy per batch element: such dims broadcast (NumPy rules, equal ranks), so a
// grid shared by all the drones of a scenario is read in place.
struct Broadcast {
  std::vector<int64_t> dims;
  int64_t count = 1;
  template <typename Dims>
  Broadcast(const Dims& all, size_t trailing) {
    const size_t nd = all.size() >= trailing ? all.size() - trailing : 0;
    for (size_t d = 0; d < nd; ++d) dims.push_back(all[d]), count *= all[d];
  }
  // Same rank as `out`, each dim equal to out's or 1.
  bool fits(const Broadcast& out) const {
    if (dims.size() != out.dims.size()) return false;
    for (size_t d = 0; d < dims.size(); ++d)
      if (dims[d] != 1 && dims[d] != out.dims[d]) return false;
    return true;
  }
  // Flat batch index in this buffer of the element read by output batch element `b`.
  int64_t index(int64_t b, const Broadcast& out) const {
    int64_t idx = 0, stride = 1;
    for (size_t d = dims.size(); d-- > 0;) {
      const int64_t o = b % out.dims[d];
      b /= out.dims[d];
      if (dims[d] != 1) idx += o * stride;
      stride *= dims[d];
    }
    return idx;
  }
};

// Whether two buffers have the same dimensions (a grid that goes with another, e.g. its
// clearance or descent steps).
template <typename A, typename B>
bool same_dims(const A& a, const B& b) {
  const auto da = a.dimensions(), db = b.dimensions();
  return da.size() == db.size() && std::equal(da.begin(), da.end(), db.begin());
}

#define GF_INLINE inline __attribute__((always_inline))
// Several instruction sets in one library (the loader picks the best one): only where the
// loader passes GOFLOCK_TARGET_CLONES (x86-64 ELF; elsewhere GCC/Clang reject the attribute).
#ifdef GOFLOCK_TARGET_CLONES
#define GF_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
// The line of sight also needs FMA (std::fma is a libm call on the baseline x86-64).
#define GF_CLONES_FMA __attribute__((target_clones("avx512f", "arch=x86-64-v3", "default")))
#else
#define GF_CLONES
#define GF_CLONES_FMA
#endif

// Minimum and maximum by value (std::min's references kept GCC from vectorising the loops);
// the same result as jnp.minimum / jnp.maximum for the non-NaN values that occur.
GF_INLINE float vmin(float a, float b) { return b < a ? b : a; }
GF_INLINE float vmax(float a, float b) { return a < b ? b : a; }

// 8 floats (GCC/Clang vector extensions: AVX where the function's target has it, two SSE
// halves otherwise); comparisons give all-ones / all-zeros lanes.
typedef float V8f __attribute__((vector_size(32)));
typedef int32_t V8i __attribute__((vector_size(32)));
GF_INLINE V8f load8(const float* p) {
  V8f v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
GF_INLINE V8f select8(V8i mask, V8f a, V8f b) {
  return reinterpret_cast<V8f>((mask & reinterpret_cast<V8i>(a)) | (~mask & reinterpret_cast<V8i>(b)));
}

// Scratch buffers, one set per thread (two host devices run their programs on two threads).
// Blocked cells are carried as a float "wall" (0 free, +inf blocked): where(free, v, inf) is
// max(v, wall) exactly for the v >= 0 that occur, and a float max vectorises where a bool
// select did not.
struct Scratch {
  std::vector<float> wall, wall_t;  // [X, Y, Z] and its [Z, X*Y] transpose
  std::vector<float> slab;          // (A + 2) x (B + 2) padded copy of the previous slab
  std::vector<float> pad;           // (X + 2) x (Y + 2) x (Z + 2) padded copy of the field
  Grid pad_grid{-1, -1, -1};        // the grid `pad` was laid out for (its border is +inf)
  std::vector<float> z1, y1, yz, col;
};

// Relax slab `cur` (A rows of B cells, row stride `stride_a`) from the padded previous slab P
// through its 9 offset neighbours (JAX: grid_astar._relax_from_slab).
GF_INLINE void relax_slab(const float* __restrict P, float* __restrict cur,
                          const float* __restrict wall, int64_t A, int64_t B, int64_t stride_a) {
  const int64_t w = B + 2;
  for (int64_t a = 0; a < A; ++a) {
    const float* pm = P + a * w;
    const float* p0 = pm + w;
    const float* pp = p0 + w;
    float* __restrict row = cur + a * stride_a;
    const float* __restrict wrow = wall + a * stride_a;
    for (int64_t b = 0; b < B; ++b) {
      const float q0 = p0[b + 1];
      const float q1 = vmin(p0[b], p0[b + 2]);
      const float q0a = vmin(pm[b + 1], pp[b + 1]);
      const float q1a = vmin(vmin(pm[b], pm[b + 2]), vmin(pp[b], pp[b + 2]));
      const float cand =
          vmin(vmin(q0 + 1.0f, q1 + kSqrt2), vmin(q0a + kSqrt2, q1a + kSqrt3));
      row[b] = vmax(vmin(row[b], cand), wrow[b]);
    }
  }
}

GF_INLINE void load_slab(float* __restrict P, const float* __restrict cur, int64_t A, int64_t B,
                         int64_t stride_a) {
  const int64_t w = B + 2;
  for (int64_t a = 0; a < A; ++a)
    for (int64_t b = 0; b < B; ++b) P[(a + 1) * w + 1 + b] = cur[a * stride_a + b];
}

// Gauss-Seidel sweep over `n` slabs `slab_stride` apart, forward then backward.
GF_INLINE void sweep9(float* d, const float* wall, int64_t n, int64_t slab_stride, int64_t A,
                      int64_t B, int64_t stride_a, Scratch& s) {
  s.slab.assign((A + 2) * (B + 2), kInf);
  for (int64_t i = 0; i < n; ++i) {
    relax_slab(s.slab.data(), d + i * slab_stride, wall + i * slab_stride, A, B, stride_a);
    load_slab(s.slab.data(), d + i * slab_stride, A, B, stride_a);
  }
  std::fill(s.slab.begin(), s.slab.end(), kInf);
  for (int64_t i = n - 1; i >= 0; --i) {
    relax_slab(s.slab.data(), d + i * slab_stride, wall + i * slab_stride, A, B, stride_a);
    load_slab(s.slab.data(), d + i * slab_stride, A, B, stride_a);
  }
}

// out[c][r] = in[r][c] for in [rows, cols], in 16 x 16 blocks (each block's lines stay in L1).
GF_INLINE void transpose(const float* __restrict in, float* __restrict out, int64_t rows,
                         int64_t cols) {
  constexpr int64_t kB = 16;
  for (int64_t r0 = 0; r0 < rows; r0 += kB)
    for (int64_t c0 = 0; c0 < cols; c0 += kB) {
      const int64_t r1 = r0 + kB < rows ? r0 + kB : rows, c1 = c0 + kB < cols ? c0 + kB : cols;
      for (int64_t c = c0; c < c1; ++c)
        for (int64_t r = r0; r < r1; ++r) out[c * rows + r] = in[r * cols + c];
    }
}

// Z sweeps through the straight neighbour only (JAX: grid_astar._relax_straight), on the field
// transposed to [Z, X*Y] so that each step is one contiguous, vectorised slab.
GF_INLINE void sweep_z(float* __restrict d, const Grid& g, Scratch& s) {
  const int64_t cols = g.nx * g.ny, nz = g.nz;
  s.col.resize(cols * nz);
  float* __restrict t = s.col.data();
  const float* __restrict wt = s.wall_t.data();
  transpose(d, t, cols, nz);
  for (int64_t c = 0; c < cols; ++c) t[c] = vmax(t[c], wt[c]);
  for (int64_t k = 1; k < nz; ++k) {
    float* __restrict cur = t + k * cols;
    const float* __restrict prev = cur - cols;
    const float* __restrict w = wt + k * cols;
    for (int64_t c = 0; c < cols; ++c) cur[c] = vmax(vmin(cur[c], prev[c] + 1.0f), w[c]);
  }
  for (int64_t k = nz - 2; k >= 0; --k) {
    float* __restrict cur = t + k * cols;
    const float* __restrict next = cur + cols;
    const float* __restrict w = wt + k * cols;
    for (int64_t c = 0; c < cols; ++c) cur[c] = vmax(vmin(cur[c], next[c] + 1.0f), w[c]);
  }
  transpose(t, d, nz, cols);
}

// One round (JAX: grid_astar._sweep_round): X and Y sweeps through 9 neighbours, Z straight.
// (The backward Z sweep's first slab, k = nz - 1, relaxes from +inf: only the wall applies,
// which the forward sweep already did.)
GF_INLINE void sweep_round(float* d, const Grid& g, Scratch& s) {
  const float* wall = s.wall.data();
  sweep9(d, wall, g.nx, g.ny * g.nz, g.ny, g.nz, g.nz, s);  // slabs i: rows j, cells k
  sweep9(d, wall, g.ny, g.nz, g.nx, g.nz, g.ny * g.nz, s);  // slabs j: rows i, cells k
  sweep_z(d, g, s);
}

// One row of the Jacobi relaxation: d[k] <- max(min(d[k], seed[k], cand[k]), wall[k]) from the
// separable minima around it; returns how many cells changed.
GF_INLINE int32_t bellman_row(
    const float* __restrict pxm, const float* __restrict pxp, const float* __restrict y1m,
    const float* __restrict y1c, const float* __restrict y1p, const float* __restrict z1m,
    const float* __restrict z1c, const float* __restrict z1p, const float* __restrict yzm,
    const float* __restrict yzc, const float* __restrict yzp, const float* __restrict seed,
    const float* __restrict wall, float* __restrict d, int64_t Z) {
  int32_t changed = 0;
  for (int64_t k = 0; k < Z; ++k) {
    const float one = vmin(vmin(pxm[k], pxp[k]), vmin(y1c[k], z1c[k]));
    const float two =
        vmin(vmin(vmin(y1m[k], y1p[k]), vmin(z1m[k], z1p[k])), yzc[k]);
    const float three = vmin(yzm[k], yzp[k]);
    const float cand = vmin(vmin(one + 1.0f, two + kSqrt2), three + kSqrt3);
    const float old = d[k];
    const float v = vmax(vmin(vmin(old, seed[k]), cand), wall[k]);
    changed += v != old;
    d[k] = v;
  }
  return changed;
}

// One Jacobi relaxation over all 26 neighbours in place (JAX: grid_astar.bellman_relax, the same
// separable minima); returns whether it changed nothing.
GF_INLINE bool bellman(float* __restrict d, const float* __restrict seed, const Grid& g,
                       Scratch& s) {
  const int64_t X = g.nx, Y = g.ny, Z = g.nz, PY = Y + 2, PZ = Z + 2;
  // The border stays +inf between calls of the same shape; another shape (even of the same
  // size) moves the border, so the buffer is laid out again.
  if (s.pad_grid.nx != X || s.pad_grid.ny != Y || s.pad_grid.nz != Z) {
    s.pad.assign((X + 2) * PY * PZ, kInf);
    s.pad_grid = g;
  }
  float* __restrict p = s.pad.data();
  const float* __restrict wall = s.wall.data();
  for (int64_t i = 0; i < X; ++i)
    for (int64_t j = 0; j < Y; ++j)
      for (int64_t k = 0; k < Z; ++k)
        p[((i + 1) * PY + j + 1) * PZ + 1 + k] = d[(i * Y + j) * Z + k];
  // z1[i', j', k] = min over k +- 1 (i', j' padded), y1[i', j, k] and yz[i', j, k] over j +- 1.
  s.z1.resize((X + 2) * PY * Z);
  s.y1.resize((X + 2) * Y * Z);
  s.yz.resize((X + 2) * Y * Z);
  float* __restrict z1 = s.z1.data();
  float* __restrict y1 = s.y1.data();
  float* __restrict yz = s.yz.data();
  for (int64_t r = 0; r < (X + 2) * PY; ++r)
    for (int64_t k = 0; k < Z; ++k) z1[r * Z + k] = vmin(p[r * PZ + k], p[r * PZ + k + 2]);
  for (int64_t i = 0; i < X + 2; ++i)
    for (int64_t j = 0; j < Y; ++j)
      for (int64_t k = 0; k < Z; ++k) {
        y1[(i * Y + j) * Z + k] = vmin(p[(i * PY + j) * PZ + 1 + k], p[(i * PY + j + 2) * PZ + 1 + k]);
        yz[(i * Y + j) * Z + k] = vmin(z1[(i * PY + j) * Z + k], z1[(i * PY + j + 2) * Z + k]);
      }
  int32_t changed = 0;  // cells changed (an integer sum: it vectorises, a bool "and" did not)
  for (int64_t i = 0; i < X; ++i)
    for (int64_t j = 0; j < Y; ++j) {
      const int64_t I = i + 1;  // padded index along X
      const int64_t base = (i * Y + j) * Z;
      changed += bellman_row(
          p + ((I - 1) * PY + j + 1) * PZ + 1, p + ((I + 1) * PY + j + 1) * PZ + 1,
          y1 + ((I - 1) * Y + j) * Z, y1 + (I * Y + j) * Z, y1 + ((I + 1) * Y + j) * Z,
          z1 + ((I - 1) * PY + j + 1) * Z, z1 + (I * PY + j + 1) * Z, z1 + ((I + 1) * PY + j + 1) * Z,
          yz + ((I - 1) * Y + j) * Z, yz + (I * Y + j) * Z, yz + ((I + 1) * Y + j) * Z,
          seed + base, wall + base, d + base, Z);
    }
  return changed == 0;
}

// One batch element. Compiled for several instruction sets on x86-64 (GF_CLONES).
GF_CLONES void solve(
    const bool* fr, const float* seed, const float* init, bool check_init, int32_t max_rounds,
    const Grid& g, float* d, bool* converged, int32_t* rounds) {
  thread_local Scratch s;
  const int64_t n = g.nx * g.ny * g.nz, cols = g.nx * g.ny;
  s.wall.resize(n);
  s.wall_t.resize(n);
  // 0x7f800000 is +inf: the bit pattern, so the loop has no branch (fr is random).
  auto* wall_bits = reinterpret_cast<uint32_t*>(s.wall.data());
  const auto* fr_bytes = reinterpret_cast<const uint8_t*>(fr);
  for (int64_t c = 0; c < n; ++c) wall_bits[c] = (1u - fr_bytes[c]) * 0x7f800000u;
  for (int64_t c = 0; c < n; ++c) d[c] = vmax(vmin(seed[c], init[c]), s.wall[c]);
  bool conv = check_init ? bellman(d, seed, g, s) : false;
  int32_t r = 0;
  while (!conv && r < max_rounds) {
    if (r == 0) transpose(s.wall.data(), s.wall_t.data(), cols, g.nz);  // the Z sweeps' walls
    sweep_round(d, g, s);
    conv = bellman(d, seed, g, s);
    ++r;
  }
  *converged = conv;
  *rounds = r;
}

ffi::Error SweepToFixedPoint(ffi::Buffer<ffi::PRED> free, ffi::Buffer<ffi::F32> seed,
                             ffi::Buffer<ffi::F32> init, ffi::Buffer<ffi::PRED> check_init,
                             int32_t max_rounds, ffi::ResultBuffer<ffi::F32> dist,
                             ffi::ResultBuffer<ffi::PRED> converged,
                             ffi::ResultBuffer<ffi::S32> rounds) {
  Batched shape;
  if (!batched_grid(free, &shape))
    return ffi::Error::InvalidArgument("free must be [..., X, Y, Z]");
  const Grid& g = shape.g;
  const int64_t n = shape.n, batch = shape.batch;
  if (seed.element_count() != free.element_count() || init.element_count() != free.element_count())
    return ffi::Error::InvalidArgument("free, seed and init must have the same shape");
  if (static_cast<int64_t>(check_init.element_count()) != batch)
    return ffi::Error::InvalidArgument("check_init must have the batch shape");
  for (int64_t b = 0; b < batch; ++b)
    solve(free.typed_data() + b * n, seed.typed_data() + b * n, init.typed_data() + b * n,
          check_init.typed_data()[b], max_rounds, g, dist->typed_data() + b * n,
          converged->typed_data() + b, rounds->typed_data() + b);
  return ffi::Error::Success();
}


// ---------------------------------------------------------------------------------------------
// Path descent (JAX: grid_astar.descend_path): the same 26 and 125 offsets in the same order,
// the same float32 sums d + cost and first-index argmin, out-of-grid cells +inf.

struct Offsets {
  int32_t o[125][3];
  float cost[125];
  int n;
};

// itertools.product over `lo..hi` per axis, (0, 0, 0) skipped when `skip_zero`.
Offsets make_offsets(int lo, int hi, bool skip_zero) {
  Offsets t{};
  for (int a = lo; a <= hi; ++a)
    for (int b = lo; b <= hi; ++b)
      for (int c = lo; c <= hi; ++c) {
        if (skip_zero && a == 0 && b == 0 && c == 0) continue;
        t.o[t.n][0] = a, t.o[t.n][1] = b, t.o[t.n][2] = c;
        t.cost[t.n] = static_cast<float>(std::sqrt(static_cast<double>(a * a + b * b + c * c)));
        ++t.n;
      }
  return t;
}

inline float at(const float* d, const Grid& g, int64_t i, int64_t j, int64_t k) {
  if (i < 0 || j < 0 || k < 0 || i >= g.nx || j >= g.ny || k >= g.nz) return kInf;
  return d[(i * g.ny + j) * g.nz + k];
}

// Index of the neighbour minimising d + cost (first on ties, 0 if all are +inf) and its d.
// `linear` (optional): the offsets as flat index steps in this grid, used when every
// neighbour is inside it (the same values as `at`, without its bounds checks).
inline int best_neighbour(const float* d, const Grid& g, const int32_t* c, const Offsets& t,
                          float* d_best, const int64_t* linear = nullptr) {
  int best = 0;
  float best_score = kInf, best_d = kInf;
  const bool interior = linear != nullptr && c[0] >= 1 && c[1] >= 1 && c[2] >= 1 &&
                        c[0] < g.nx - 1 && c[1] < g.ny - 1 && c[2] < g.nz - 1;
  const float* centre = d + (c[0] * g.ny + c[1]) * g.nz + c[2];
  for (int n = 0; n < t.n; ++n) {
    const float dn = interior ? centre[linear[n]]
                              : at(d, g, c[0] + t.o[n][0], c[1] + t.o[n][1], c[2] + t.o[n][2]);
    const float score = dn + t.cost[n];
    if (score < best_score || n == 0) best = n, best_score = score, best_d = dn;
  }
  *d_best = best_d;
  return best;
}

constexpr uint8_t kStay = 26;  // a descent step's code: stay put (no strict decrease)

// The descent from `start`; `steps` (optional, descent_steps of d): each cell's 26-neighbour
// step looked up instead of chosen (the same choice, made once per cell for the whole map).
void descend(const float* d, const Grid& g, const int32_t* start, int64_t n_steps, int32_t* path,
             const uint8_t* steps = nullptr) {
  static const Offsets k26 = make_offsets(-1, 1, true);
  static const Offsets k125 = make_offsets(-2, 2, false);
  int64_t linear26[26];
  for (int n = 0; n < k26.n; ++n)
    linear26[n] = (k26.o[n][0] * g.ny + k26.o[n][1]) * g.nz + k26.o[n][2];
  int32_t c[3];
  const int64_t dims[3] = {g.nx, g.ny, g.nz};
  for (int a = 0; a < 3; ++a)
    c[a] = static_cast<int32_t>(std::clamp<int64_t>(start[a], 0, dims[a] - 1));
  std::copy(c, c + 3, path);
  for (int64_t s = 1; s <= n_steps; ++s) {
    const float here = at(d, g, c[0], c[1], c[2]);
    float d_best;
    if (s == 1 && !(here < kInf)) {  // escape from an inf cell: best finite cell of the 5^3 box
      const int n = best_neighbour(d, g, c, k125, &d_best);
      if (d_best + k125.cost[n] < kInf)
        for (int a = 0; a < 3; ++a) c[a] += k125.o[n][a];
    } else {
      int n;
      if (steps != nullptr) {
        n = steps[(c[0] * g.ny + c[1]) * g.nz + c[2]];
      } else {
        n = best_neighbour(d, g, c, k26, &d_best, linear26);
        if (!(d_best < here)) n = kStay;
      }
      if (n != kStay)
        for (int a = 0; a < 3; ++a) c[a] += k26.o[n][a];
      else {  // stopped: it stays put for good (a strict decrease is needed to move)
        for (int64_t r = s; r <= n_steps; ++r) std::copy(c, c + 3, path + 3 * r);
        return;
      }
    }
    std::copy(c, c + 3, path + 3 * s);
  }
}

template <typename StepsBuf>
ffi::Error descend_path_impl(ffi::Buffer<ffi::F32> dist, const StepsBuf* steps,
                             ffi::Buffer<ffi::S32> start, ffi::ResultBuffer<ffi::S32> path) {
  Batched shape;
  if (!batched_grid(dist, &shape))
    return ffi::Error::InvalidArgument("dist must be [..., X, Y, Z]");
  const Grid& g = shape.g;
  const auto pdims = path->dimensions();
  const Broadcast out(pdims, 2);
  const Broadcast d_in(dist.dimensions(), 3), s_in(start.dimensions(), 1);
  if (pdims.size() < 2 || !d_in.fits(out) || !s_in.fits(out))
    return ffi::Error::InvalidArgument("dist [..., X, Y, Z], start [..., 3]: leading dims differ");
  if (steps != nullptr && !same_dims(*steps, dist))
    return ffi::Error::InvalidArgument("descend_path: steps must have dist's shape");
  const int64_t n_steps = pdims[pdims.size() - 2] - 1;
  for (int64_t b = 0; b < out.count; ++b) {
    const int64_t d_at = d_in.index(b, out) * shape.n;
    descend(dist.typed_data() + d_at, g, start.typed_data() + 3 * s_in.index(b, out), n_steps,
            path->typed_data() + b * 3 * (n_steps + 1),
            steps != nullptr ? steps->typed_data() + d_at : nullptr);
  }
  return ffi::Error::Success();
}

ffi::Error DescendPath(ffi::Buffer<ffi::F32> dist, ffi::Buffer<ffi::S32> start,
                       ffi::ResultBuffer<ffi::S32> path) {
  return descend_path_impl<ffi::Buffer<ffi::U8>>(dist, nullptr, start, path);
}

ffi::Error DescendPathSteps(ffi::Buffer<ffi::F32> dist, ffi::Buffer<ffi::U8> steps,
                            ffi::Buffer<ffi::S32> start, ffi::ResultBuffer<ffi::S32> path) {
  return descend_path_impl(dist, &steps, start, path);
}

// Each cell's 26-neighbour step of the descent (JAX: grid_astar.descent_steps): the neighbour
// index n (the order of the offsets) minimising d + cost, first on ties, when its d is below
// the cell's own, else kStay; the same float32 sums and comparisons as best_neighbour. Over a
// copy of d padded with +inf (out-of-grid cells) a neighbour is a constant step of the flat
// index, so each x-plane is one long vectorised run (the padding cells between its rows are
// computed too, and dropped).
//   Input  dist  f32[..., X, Y, Z]     Output  steps  u8[..., X, Y, Z]
GF_CLONES void descent_steps_one(const float* d, const Grid& g, uint8_t* steps,
                                 std::vector<float>& pad_buf, std::vector<float>& run_buf) {
  static const Offsets k26 = make_offsets(-1, 1, true);
  const int64_t PY = g.ny + 2, PZ = g.nz + 2, Z = g.nz;
  constexpr int64_t kBlock = 16;  // cells of a run whose minima stay in registers: 2 vectors
  // (the last block of a run reads up to kBlock cells past it: a margin after the padding)
  pad_buf.assign((g.nx + 2) * PY * PZ + kBlock, kInf);
  float* __restrict pad = pad_buf.data();
  for (int64_t i = 0; i < g.nx; ++i)
    for (int64_t j = 0; j < g.ny; ++j)
      std::copy(d + (i * g.ny + j) * Z, d + (i * g.ny + j + 1) * Z,
                pad + ((i + 1) * PY + j + 1) * PZ + 1);
  const int64_t run = (g.ny - 1) * PZ + Z;  // cell (i, 0, 0) .. (i, Y-1, Z-1), padded
  run_buf.resize(run + kBlock);
  float* __restrict best = run_buf.data();  // the index, as a float (one vector type)
  int64_t step[26];
  for (int n = 0; n < k26.n; ++n) step[n] = (k26.o[n][0] * PY + k26.o[n][1]) * PZ + k26.o[n][2];
  for (int64_t i = 0; i < g.nx; ++i) {
    const float* centre = pad + ((i + 1) * PY + 1) * PZ + 1;
    for (int64_t x0 = 0; x0 < run; x0 += kBlock) {  // two vectors of 8 cells in registers
      const float* c0 = centre + x0;
      V8f score[2], index[2];
      for (int h = 0; h < 2; ++h) {
        score[h] = load8(c0 + step[0] + 8 * h) + k26.cost[0];
        index[h] = V8f{} + 0.0f;
      }
      for (int n = 1; n < k26.n; ++n) {
        const float cost = k26.cost[n], idx = static_cast<float>(n);
        for (int h = 0; h < 2; ++h) {
          const V8f sc = load8(c0 + step[n] + 8 * h) + cost;
          const V8i better = sc < score[h];
          score[h] = select8(better, sc, score[h]);
          index[h] = select8(better, V8f{} + idx, index[h]);
        }
      }
      std::memcpy(best + x0, index, sizeof index);
    }
    for (int64_t j = 0; j < g.ny; ++j) {
      uint8_t* __restrict out = steps + (i * g.ny + j) * Z;
      const int64_t x0 = j * PZ;
      for (int64_t k = 0; k < Z; ++k) {
        const int n = static_cast<int>(best[x0 + k]);
        out[k] = centre[x0 + k + step[n]] < centre[x0 + k] ? static_cast<uint8_t>(n) : kStay;
      }
    }
  }
}

ffi::Error DescentSteps(ffi::Buffer<ffi::F32> dist, ffi::ResultBuffer<ffi::U8> steps) {
  Batched shape;
  if (!batched_grid(dist, &shape))
    return ffi::Error::InvalidArgument("dist must be [..., X, Y, Z]");
  thread_local std::vector<float> pad, row;
  for (int64_t b = 0; b < shape.batch; ++b)
    descent_steps_one(dist.typed_data() + b * shape.n, shape.g,
                      steps->typed_data() + b * shape.n, pad, row);
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// Dilation by the 3 x 3 x 3 cube (JAX: depth_perception._dilate_cube3): separable ORs along
// each axis, outside the grid False. Bytes 0/1 (XLA's bool layout), so each pass is a plain
// vectorised loop of byte ORs.

void dilate3(const uint8_t* in, const Grid& g, uint8_t* out, std::vector<uint8_t>& tmp) {
  const int64_t X = g.nx, Y = g.ny, Z = g.nz, n = X * Y * Z, SI = Y * Z;
  tmp.resize(n);
  uint8_t* t = tmp.data();
  // along Z (within each row of Z bytes)
  for (int64_t r = 0; r < X * Y; ++r) {
    const uint8_t* a = in + r * Z;
    uint8_t* o = out + r * Z;
    o[0] = a[0] | (Z > 1 ? a[1] : 0);
    for (int64_t k = 1; k + 1 < Z; ++k) o[k] = a[k - 1] | a[k] | a[k + 1];
    if (Z > 1) o[Z - 1] = a[Z - 2] | a[Z - 1];
  }
  // along Y (rows j +- 1 of each X slab)
  for (int64_t i = 0; i < X; ++i)
    for (int64_t j = 0; j < Y; ++j) {
      const uint8_t* a = out + i * SI + j * Z;
      uint8_t* o = t + i * SI + j * Z;
      const uint8_t* am = j > 0 ? a - Z : a;
      const uint8_t* ap = j + 1 < Y ? a + Z : a;
      for (int64_t k = 0; k < Z; ++k) o[k] = am[k] | a[k] | ap[k];
    }
  // along X (slabs i +- 1)
  for (int64_t i = 0; i < X; ++i) {
    const uint8_t* a = t + i * SI;
    const uint8_t* am = i > 0 ? a - SI : a;
    const uint8_t* ap = i + 1 < X ? a + SI : a;
    uint8_t* o = out + i * SI;
    for (int64_t e = 0; e < SI; ++e) o[e] = am[e] | a[e] | ap[e];
  }
}

ffi::Error DilateCube3(ffi::Buffer<ffi::PRED> occ, ffi::ResultBuffer<ffi::PRED> out) {
  Batched shape;
  if (!batched_grid(occ, &shape))
    return ffi::Error::InvalidArgument("occ must be [..., X, Y, Z]");
  const Grid& g = shape.g;
  const int64_t n = shape.n, batch = shape.batch;
  thread_local std::vector<uint8_t> tmp;
  const auto* in = reinterpret_cast<const uint8_t*>(occ.typed_data());
  auto* o = reinterpret_cast<uint8_t*>(out->typed_data());
  for (int64_t b = 0; b < batch; ++b) dilate3(in + b * n, g, o + b * n, tmp);
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// Line of sight (JAX: grid_astar.line_of_sight / _first_hidden): sample s of a -> b is
// a + t[s] (b - a), which XLA's CPU code computes as one fused multiply-add where its code may
// use FMA instructions and as a product and a sum otherwise (`fused`, from the caller: see
// native.xla_fuses_multiply_add),
// rounded to its nearest cell floor(p + 0.5); cells outside the grid and samples with
// t < skip count as free.

// Sample a + t ab (p) and its cell floor(p + 0.5) (c); whether the cell is inside the grid.
// Always inlined, so it takes the instruction set of the line-of-sight form that calls it.
GF_INLINE bool sample_cell(const float* a, const float* ab, float t, bool fused,
                           const int64_t dims[3], float p[3], int64_t c[3]) {
  bool inside = true;
  for (int k = 0; k < 3; ++k) {
    p[k] = fused ? std::fma(t, ab[k], a[k]) : t * ab[k] + a[k];
    c[k] = static_cast<int64_t>(std::floor(p[k] + 0.5f));
    inside &= c[k] >= 0 && c[k] < dims[k];
  }
  return inside;
}

GF_CLONES_FMA bool line_of_sight(const uint8_t* free, const Grid& g, const float* a,
                                 const float* b, float skip, const float* t, int64_t n_samples,
                                 bool fused) {
  const float ab[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  const int64_t dims[3] = {g.nx, g.ny, g.nz};
  for (int64_t s = 0; s < n_samples; ++s) {
    if (t[s] < skip) continue;
    float p[3];
    int64_t c[3];
    if (sample_cell(a, ab, t[s], fused, dims, p, c) && !free[(c[0] * g.ny + c[1]) * g.nz + c[2]])
      return false;
  }
  return true;
}

#ifdef GOFLOCK_TARGET_CLONES
// line_of_sight 16 samples at a time (AVX-512): the same sample, + 0.5 and floor, so the same
// cells; the floors are clamped to [-1, dim] before the integer conversion (the same cell
// inside the grid, still outside when outside). The free bytes are gathered as 32-bit words at
// min(index, n - 4), shifted, so no read passes the end of the grid (needs n >= 4).
__attribute__((target("avx512f"))) bool line_of_sight_x16(const uint8_t* free, const Grid& g,
                                                         const float* a, const float* b,
                                                         float skip, const float* t,
                                                         int64_t n_samples, bool fused) {
  const __m512 av[3] = {_mm512_set1_ps(a[0]), _mm512_set1_ps(a[1]), _mm512_set1_ps(a[2])};
  const __m512 dv[3] = {_mm512_set1_ps(b[0] - a[0]), _mm512_set1_ps(b[1] - a[1]),
                        _mm512_set1_ps(b[2] - a[2])};
  const __m512 dims[3] = {_mm512_set1_ps(static_cast<float>(g.nx)),
                          _mm512_set1_ps(static_cast<float>(g.ny)),
                          _mm512_set1_ps(static_cast<float>(g.nz))};
  const __m512 half = _mm512_set1_ps(0.5f), minus_one = _mm512_set1_ps(-1.0f);
  const __m512 zero = _mm512_setzero_ps(), skip_v = _mm512_set1_ps(skip);
  const __m512i ny = _mm512_set1_epi32(static_cast<int32_t>(g.ny));
  const __m512i nz = _mm512_set1_epi32(static_cast<int32_t>(g.nz));
  const __m512i last = _mm512_set1_epi32(static_cast<int32_t>(g.nx * g.ny * g.nz - 4));
  const __m512i byte_mask = _mm512_set1_epi32(0xff), zero_i = _mm512_setzero_si512();
  for (int64_t s0 = 0; s0 < n_samples; s0 += 16) {
    const int64_t m = std::min<int64_t>(16, n_samples - s0);
    const __mmask16 live = static_cast<__mmask16>(m == 16 ? 0xffff : (1u << m) - 1);
    const __m512 ts = _mm512_maskz_loadu_ps(live, t + s0);
    __mmask16 tested = live & _mm512_cmp_ps_mask(ts, skip_v, _CMP_NLT_UQ);  // !(t < skip)
    __m512i c[3];
    for (int k = 0; k < 3; ++k) {
      const __m512 p = fused ? _mm512_fmadd_ps(ts, dv[k], av[k])
                             : _mm512_add_ps(_mm512_mul_ps(ts, dv[k]), av[k]);
      __m512 x = _mm512_add_ps(p, half);
      x = _mm512_roundscale_ps(x, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
      tested &= _mm512_cmp_ps_mask(x, zero, _CMP_GE_OQ) & _mm512_cmp_ps_mask(x, dims[k], _CMP_LT_OQ);
      c[k] = _mm512_cvttps_epi32(_mm512_min_ps(_mm512_max_ps(x, minus_one), dims[k]));
    }
    const __m512i flat = _mm512_add_epi32(
        _mm512_mullo_epi32(_mm512_add_epi32(_mm512_mullo_epi32(c[0], ny), c[1]), nz), c[2]);
    const __m512i at = _mm512_min_epi32(flat, last);
    const __m512i word = _mm512_mask_i32gather_epi32(zero_i, tested, at, free, 1);
    const __m512i shift = _mm512_slli_epi32(_mm512_sub_epi32(flat, at), 3);
    const __m512i byte = _mm512_and_si512(_mm512_srlv_epi32(word, shift), byte_mask);
    if (_mm512_mask_cmpeq_epi32_mask(tested, byte, zero_i)) return false;
  }
  return true;
}
#endif

#ifdef GOFLOCK_TARGET_CLONES
// line_of_sight 8 samples at a time (AVX2 + FMA, CPUs without AVX-512): the same steps as
// line_of_sight_x16, lane masks as all-ones vectors instead of mask registers.
__attribute__((target("avx2,fma"))) bool line_of_sight_x8(const uint8_t* free, const Grid& g,
                                                        const float* a, const float* b,
                                                        float skip, const float* t,
                                                        int64_t n_samples, bool fused) {
  const __m256 av[3] = {_mm256_set1_ps(a[0]), _mm256_set1_ps(a[1]), _mm256_set1_ps(a[2])};
  const __m256 dv[3] = {_mm256_set1_ps(b[0] - a[0]), _mm256_set1_ps(b[1] - a[1]),
                        _mm256_set1_ps(b[2] - a[2])};
  const __m256 dims[3] = {_mm256_set1_ps(static_cast<float>(g.nx)),
                          _mm256_set1_ps(static_cast<float>(g.ny)),
                          _mm256_set1_ps(static_cast<float>(g.nz))};
  const __m256 half = _mm256_set1_ps(0.5f), minus_one = _mm256_set1_ps(-1.0f);
  const __m256 zero = _mm256_setzero_ps(), skip_v = _mm256_set1_ps(skip);
  const __m256i ny = _mm256_set1_epi32(static_cast<int32_t>(g.ny));
  const __m256i nz = _mm256_set1_epi32(static_cast<int32_t>(g.nz));
  const __m256i last = _mm256_set1_epi32(static_cast<int32_t>(g.nx * g.ny * g.nz - 4));
  const __m256i byte_mask = _mm256_set1_epi32(0xff), zero_i = _mm256_setzero_si256();
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  for (int64_t s0 = 0; s0 < n_samples; s0 += 8) {
    const int32_t m = static_cast<int32_t>(std::min<int64_t>(8, n_samples - s0));
    const __m256i live = _mm256_cmpgt_epi32(_mm256_set1_epi32(m), lane);  // lanes < m
    const __m256 ts = _mm256_maskload_ps(t + s0, live);
    __m256 tested = _mm256_and_ps(_mm256_castsi256_ps(live),
                                  _mm256_cmp_ps(ts, skip_v, _CMP_NLT_UQ));  // !(t < skip)
    __m256i c[3];
    for (int k = 0; k < 3; ++k) {
      const __m256 p = fused ? _mm256_fmadd_ps(ts, dv[k], av[k])
                             : _mm256_add_ps(_mm256_mul_ps(ts, dv[k]), av[k]);
      __m256 x = _mm256_add_ps(p, half);
      x = _mm256_floor_ps(x);
      tested = _mm256_and_ps(tested, _mm256_and_ps(_mm256_cmp_ps(x, zero, _CMP_GE_OQ),
                                                   _mm256_cmp_ps(x, dims[k], _CMP_LT_OQ)));
      c[k] = _mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(x, minus_one), dims[k]));
    }
    const __m256i flat = _mm256_add_epi32(
        _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(c[0], ny), c[1]), nz), c[2]);
    const __m256i at = _mm256_min_epi32(flat, last);
    const __m256i tested_i = _mm256_castps_si256(tested);
    const __m256i word = _mm256_mask_i32gather_epi32(
        zero_i, reinterpret_cast<const int*>(free), at, tested_i, 1);
    const __m256i shift = _mm256_slli_epi32(_mm256_sub_epi32(flat, at), 3);
    const __m256i byte = _mm256_and_si256(_mm256_srlv_epi32(word, shift), byte_mask);
    const __m256i hidden = _mm256_and_si256(_mm256_cmpeq_epi32(byte, zero_i), tested_i);
    if (!_mm256_testz_si256(hidden, hidden)) return false;
  }
  return true;
}
#endif

// Which line of sight runs: 16 samples at a time where the CPU has AVX-512, 8 where it has
// AVX2 and FMA, else one at a time; the vector forms need a grid that fits their 32-bit indices.
enum LosForm : int32_t { kLosScalar = 0, kLosX8 = 1, kLosX16 = 2 };

bool form_supported(int32_t form, const Grid& g) {
  if (form == kLosScalar) return true;
#ifdef GOFLOCK_TARGET_CLONES
  const int64_t n = g.nx * g.ny * g.nz;
  const bool fits = n >= 4 && n < (int64_t{1} << 31) && g.nx < (1 << 24) && g.ny < (1 << 24) &&
                    g.nz < (1 << 24);
  if (form == kLosX16) return fits && __builtin_cpu_supports("avx512f");
  if (form == kLosX8)
    return fits && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#endif
  return false;
}

int32_t best_form(const Grid& g) {
  for (int32_t form : {kLosX16, kLosX8})
    if (form_supported(form, g)) return form;
  return kLosScalar;
}

bool los(int32_t form, const uint8_t* free, const Grid& g, const float* a, const float* b,
         float skip, const float* t, int64_t n_samples, bool fused) {
#ifdef GOFLOCK_TARGET_CLONES
  if (form == kLosX16) return line_of_sight_x16(free, g, a, b, skip, t, n_samples, fused);
  if (form == kLosX8) return line_of_sight_x8(free, g, a, b, skip, t, n_samples, fused);
#endif
  return line_of_sight(free, g, a, b, skip, t, n_samples, fused);
}

// Chessboard clearance (JAX: grid_astar.chessboard_clearance): out[c] = min(cap, the Chebyshev
// distance in cells from c to the nearest non-free cell of the grid), 0 on non-free cells, cap
// where the grid has none. The non-free cells dilated r times by the 3 x 3 x 3 cube are those
// within distance r, so out[c] counts the r in 0 .. cap - 1 whose dilation misses c. Each
// dilation is three passes of byte ORs over the whole grid (along z with masks at the rows'
// ends, along y within each x-slab, along x), vectorised.
//   Input  free  bool[..., X, Y, Z]     Attr  cap  int32 (1..255)
//   Output clearance  u8[..., X, Y, Z]

GF_CLONES void clearance_one(const uint8_t* free, const Grid& g, int32_t cap, uint8_t* out,
                             std::vector<uint8_t>& buf) {
  const int64_t Z = g.nz, SI = g.ny * Z, n = g.nx * SI;
  buf.resize(4 * n);
  uint8_t* __restrict occ = buf.data();
  uint8_t* __restrict tmp = occ + n;
  uint8_t* __restrict lo = tmp + n;  // 0xff where the cell has a z - 1 neighbour in its row
  uint8_t* __restrict hi = lo + n;   // 0xff where it has a z + 1 neighbour
  std::fill(lo, lo + 2 * n, 0xff);
  for (int64_t row = 0; row < n; row += Z) lo[row] = 0, hi[row + Z - 1] = 0;
  for (int64_t x = 0; x < n; ++x) occ[x] = free[x] ? 0 : 1, out[x] = 0;
  for (int32_t r = 0; r < cap; ++r) {
    if (r > 0) {
      tmp[0] = occ[0] | (n > 1 ? occ[1] & hi[0] : 0);
      for (int64_t x = 1; x + 1 < n; ++x)
        tmp[x] = occ[x] | (occ[x - 1] & lo[x]) | (occ[x + 1] & hi[x]);
      if (n > 1) tmp[n - 1] = occ[n - 1] | (occ[n - 2] & lo[n - 1]);
      for (int64_t i = 0; i < g.nx; ++i) {
        const uint8_t* __restrict a = tmp + i * SI;
        uint8_t* __restrict o = occ + i * SI;
        for (int64_t e = 0; e < SI; ++e) o[e] = a[e];
        for (int64_t e = Z; e < SI; ++e) o[e] |= a[e - Z];
        for (int64_t e = 0; e + Z < SI; ++e) o[e] |= a[e + Z];
      }
      std::copy(occ, occ + n, tmp);
      for (int64_t i = 0; i < g.nx; ++i) {
        uint8_t* __restrict o = occ + i * SI;
        if (i > 0)
          for (int64_t e = 0; e < SI; ++e) o[e] |= tmp[(i - 1) * SI + e];
        if (i + 1 < g.nx)
          for (int64_t e = 0; e < SI; ++e) o[e] |= tmp[(i + 1) * SI + e];
      }
    }
    for (int64_t x = 0; x < n; ++x) out[x] += 1 - occ[x];
  }
}

ffi::Error Clearance(ffi::Buffer<ffi::PRED> free, int32_t cap, ffi::ResultBuffer<ffi::U8> out) {
  Batched shape;
  if (!batched_grid(free, &shape))
    return ffi::Error::InvalidArgument("free must be [..., X, Y, Z]");
  if (cap < 1 || cap > 255) return ffi::Error::InvalidArgument("clearance: cap must be 1..255");
  const auto* fr = reinterpret_cast<const uint8_t*>(free.typed_data());
  thread_local std::vector<uint8_t> buf;
  for (int64_t b = 0; b < shape.batch; ++b)
    clearance_one(fr + b * shape.n, shape.g, cap, out->typed_data() + b * shape.n, buf);
  return ffi::Error::Success();
}

// line_of_sight walked by a clearance grid (`clear`, as Clearance computes it from `free`):
// the same samples and the same result. A free in-grid cell c of clearance r >= 1 has every
// cell within Chebyshev distance r - 1 free (r = 1: c itself; cells outside the grid count as
// free anyway). Each coordinate of a sample's cell is monotone in t (a product, a sum or one
// fused multiply-add, + 0.5 and floor: all monotone; t ascending, checked by the caller), so
// the cells of samples s .. j lie in the box spanned by those of s and j: when the cell of j
// is within r - 1 of c, samples s .. j are free and the walk goes on after j. The jump's
// length is only a guess (one sample back if it misses, then halved); every jump is checked.
GF_CLONES_FMA bool line_of_sight_clear(const uint8_t* free, const uint8_t* clear, const Grid& g,
                                       const float* a, const float* b, float skip,
                                       const float* t, int64_t n_samples, bool fused) {
  const float ab[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  const int64_t dims[3] = {g.nx, g.ny, g.nz};
  // cells moved per sample along each axis (the guess of a jump; t is near linspace(0, 1, S))
  const float per = n_samples > 1 ? 1.0f / static_cast<float>(n_samples - 1) : 0.0f;
  const float v[3] = {std::fabs(ab[0]) * per, std::fabs(ab[1]) * per, std::fabs(ab[2]) * per};
  auto cheb = [](const int64_t x[3], const int64_t y[3]) __attribute__((always_inline)) {
    return std::max({std::llabs(x[0] - y[0]), std::llabs(x[1] - y[1]), std::llabs(x[2] - y[2])});
  };
  int64_t s = 0;
  while (s < n_samples && t[s] < skip) ++s;  // t ascending: every later sample is tested
  float p[3], pj[3];
  int64_t c[3], cj[3];
  while (s < n_samples) {
    if (!sample_cell(a, ab, t[s], fused, dims, p, c)) {  // outside the grid: free
      ++s;
      continue;
    }
    const int64_t at = (c[0] * g.ny + c[1]) * g.nz + c[2];
    if (!free[at]) return false;
    // every cell within `reach` of c is free (reach 0: c itself): guess the last sample
    // whose cell is within it (the samples until the walk leaves the cube, less one), check it
    const int64_t reach = static_cast<int64_t>(clear[at]) - 1;
    float room = static_cast<float>(n_samples);
    for (int k = 0; k < 3; ++k) {
      const float side = ab[k] >= 0.0f ? static_cast<float>(c[k] + reach) + 0.5f - p[k]
                                       : p[k] - (static_cast<float>(c[k] - reach) - 0.5f);
      if (v[k] > 0.0f) room = std::min(room, side / v[k]);
    }
    int64_t j = std::min(s + std::max<int64_t>(0, static_cast<int64_t>(std::ceil(room)) - 1),
                         n_samples - 1);
    bool first_try = true;
    while (j > s) {
      sample_cell(a, ab, t[j], fused, dims, pj, cj);
      if (cheb(cj, c) <= reach) break;
      j = first_try ? j - 1 : s + (j - s) / 2;  // a guess one sample too far, else halve
      first_try = false;
    }
    s = j + 1;  // samples up to j are free
  }
  return true;
}

bool ascending(const float* t, int64_t n) {
  for (int64_t s = 1; s < n; ++s)
    if (!(t[s - 1] <= t[s])) return false;
  return true;
}

// Index of the first of targets[0 .. n_test) not in line of sight of `agent`, else n_targets;
// with a clearance grid (`clear`, not null) the segments are walked by it (line_of_sight_clear).
template <typename ClearBuf>
ffi::Error first_hidden_impl(ffi::Buffer<ffi::PRED> free, const ClearBuf* clear,
                             ffi::Buffer<ffi::F32> agent, ffi::Buffer<ffi::F32> targets,
                             ffi::Buffer<ffi::F32> skip, ffi::Buffer<ffi::F32> t,
                             ffi::Buffer<ffi::S32> n_test, int32_t fused,
                             ffi::ResultBuffer<ffi::S32> first) {
  Batched shape;
  if (!batched_grid(free, &shape))
    return ffi::Error::InvalidArgument("free must be [..., X, Y, Z]");
  const Grid& g = shape.g;
  const Broadcast out(first->dimensions(), 0);
  const Broadcast f_in(free.dimensions(), 3), a_in(agent.dimensions(), 1);
  const Broadcast tg_in(targets.dimensions(), 2), sk_in(skip.dimensions(), 1);
  const Broadcast t_in(t.dimensions(), 1), n_in(n_test.dimensions(), 0);
  for (const Broadcast* in : {&f_in, &a_in, &tg_in, &sk_in, &t_in, &n_in})
    if (!in->fits(out)) return ffi::Error::InvalidArgument("first_hidden: leading dims differ");
  if (clear != nullptr && !same_dims(*clear, free))
    return ffi::Error::InvalidArgument("first_hidden: clearance must have free's shape");
  const auto tdims = targets.dimensions();
  const int64_t n_targets = tdims[tdims.size() - 2];
  const int64_t n_samples = t.dimensions()[t.dimensions().size() - 1];
  const int32_t form = best_form(g);
  for (int64_t b = 0; b < out.count; ++b) {
    const int64_t f_at = f_in.index(b, out) * shape.n;
    const auto* fr = reinterpret_cast<const uint8_t*>(free.typed_data()) + f_at;
    const float* ag = agent.typed_data() + 3 * a_in.index(b, out);
    const float* tg = targets.typed_data() + 3 * n_targets * tg_in.index(b, out);
    const float* sk = skip.typed_data() + n_targets * sk_in.index(b, out);
    const float* ts = t.typed_data() + n_samples * t_in.index(b, out);
    const uint8_t* cl = nullptr;
    if (clear != nullptr && ascending(ts, n_samples)) cl = clear->typed_data() + f_at;
    const int64_t m = std::min<int64_t>(n_test.typed_data()[n_in.index(b, out)], n_targets);
    int32_t hidden = static_cast<int32_t>(n_targets);
    for (int64_t i = 0; i < m; ++i) {
      const bool visible =
          cl != nullptr
              ? line_of_sight_clear(fr, cl, g, ag, tg + 3 * i, sk[i], ts, n_samples, fused != 0)
              : los(form, fr, g, ag, tg + 3 * i, sk[i], ts, n_samples, fused != 0);
      if (!visible) {
        hidden = static_cast<int32_t>(i);
        break;
      }
    }
    first->typed_data()[b] = hidden;
  }
  return ffi::Error::Success();
}

ffi::Error FirstHidden(ffi::Buffer<ffi::PRED> free, ffi::Buffer<ffi::F32> agent,
                       ffi::Buffer<ffi::F32> targets, ffi::Buffer<ffi::F32> skip,
                       ffi::Buffer<ffi::F32> t, ffi::Buffer<ffi::S32> n_test, int32_t fused,
                       ffi::ResultBuffer<ffi::S32> first) {
  return first_hidden_impl<ffi::Buffer<ffi::U8>>(free, nullptr, agent, targets, skip, t, n_test,
                                                 fused, first);
}

ffi::Error FirstHiddenClear(ffi::Buffer<ffi::PRED> free, ffi::Buffer<ffi::U8> clear,
                            ffi::Buffer<ffi::F32> agent, ffi::Buffer<ffi::F32> targets,
                            ffi::Buffer<ffi::F32> skip, ffi::Buffer<ffi::F32> t,
                            ffi::Buffer<ffi::S32> n_test, int32_t fused,
                            ffi::ResultBuffer<ffi::S32> first) {
  return first_hidden_impl(free, &clear, agent, targets, skip, t, n_test, fused, first);
}

// ---------------------------------------------------------------------------------------------
// Nearest occupied voxels (JAX: occupancy._nearest_voxels): the squared distance of voxel
// (i, j, k) to query point s is (gx[i, s] + gy[j, s]) + gz[k, s] from the per-axis terms; the
// first flat index of the minimum over voxels of d(v, 0) and of min_s d(v, s). Occupied voxels
// only; 0 when there is none.

ffi::Error NearestVoxels(ffi::Buffer<ffi::PRED> occ, ffi::Buffer<ffi::F32> gx,
                         ffi::Buffer<ffi::F32> gy, ffi::Buffer<ffi::F32> gz,
                         ffi::ResultBuffer<ffi::S32> v_first, ffi::ResultBuffer<ffi::S32> v_any) {
  Batched shape;
  if (!batched_grid(occ, &shape))
    return ffi::Error::InvalidArgument("occ must be [..., X, Y, Z]");
  const Grid& g = shape.g;
  const int64_t n = shape.n, batch = shape.batch;
  const auto qdims = gx.dimensions();
  const int64_t nq = qdims[qdims.size() - 1];
  thread_local std::vector<float> row;
  row.resize(nq);
  for (int64_t b = 0; b < batch; ++b) {
    const auto* o = reinterpret_cast<const uint8_t*>(occ.typed_data()) + b * n;
    const float* ax = gx.typed_data() + b * g.nx * nq;
    const float* ay = gy.typed_data() + b * g.ny * nq;
    const float* az = gz.typed_data() + b * g.nz * nq;
    float best_first = kInf, best_any = kInf;
    int32_t arg_first = 0, arg_any = 0;
    for (int64_t i = 0; i < g.nx; ++i)
      for (int64_t j = 0; j < g.ny; ++j) {
        const uint8_t* col = o + (i * g.ny + j) * g.nz;
        bool any = false;
        for (int64_t k = 0; k < g.nz; ++k) any |= col[k] != 0;
        if (!any) continue;
        for (int64_t s = 0; s < nq; ++s) row[s] = ax[i * nq + s] + ay[j * nq + s];
        for (int64_t k = 0; k < g.nz; ++k) {
          if (!col[k]) continue;
          const float* zk = az + k * nq;
          const float d0 = row[0] + zk[0];
          float dmin = d0;
          for (int64_t s = 1; s < nq; ++s) dmin = vmin(dmin, row[s] + zk[s]);
          const auto v = static_cast<int32_t>((i * g.ny + j) * g.nz + k);
          if (d0 < best_first) best_first = d0, arg_first = v;
          if (dmin < best_any) best_any = dmin, arg_any = v;
        }
      }
    v_first->typed_data()[b] = arg_first;
    v_any->typed_data()[b] = arg_any;
  }
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// Rasterisation of yawed boxes and vertical cylinders (JAX: geometry.rasterize over every
// primitive, with geometry._box and geometry._cylinder): cell (i, j, k) is occupied when the
// least signed distance at its centre origin + (idx + 0.5) * cell is < inflate. The same float32
// operations on the same operands, each rounded (no FMA: the caller runs this only where XLA's
// code does not fuse multiply-adds); the terms that depend only on (i, j) are computed once
// per row, the same values. cos and sin of the yaws come from the caller (XLA's own).
//   Inputs  origin  f32[..., 3]        box  f32[..., NB, 8] (centre, cos, sin, half size)
//           box_valid  bool[..., NB]   cyl  f32[..., NC, 5] (centre xy, radius, z centre,
//           half height)               cyl_valid  bool[..., NC]
//           cell_inflate  f32[..., 2]
//   Attrs   far  f32 (geometry.FAR: a padding slot's distance)
//           tiny  f32 (numerics.TINY: |x|^2 at or below which |x| is 0)
//   Output  occupied  bool[..., X, Y, Z]

// (the root of a safe value, then a select: no branch, so loops of it vectorise)
GF_INLINE float norm_sq_rooted(float sq, float tiny) {
  const bool nonzero = sq > tiny;
  const float root = std::sqrt(nonzero ? sq : 1.0f);
  return nonzero ? root : 0.0f;
}

// A cell is occupied when some primitive's distance is < inflate (the same cells as the least
// distance < inflate). A primitive outside a row's (i, j) column in xy (e01 > 0 for a box,
// er > 0 for a cylinder) is at least norm_sq_rooted(the xy part) from every cell of the row
// (float32 rounding is monotone and the z part adds a square >= 0): rows it cannot reach are
// skipped, exactly.
GF_CLONES void rasterize_one(const float* origin, const float* box, const uint8_t* box_valid,
                             int64_t nb, const float* cyl, const uint8_t* cyl_valid, int64_t nc,
                             float cell, float inflate, float far, float tiny, const Grid& g,
                             uint8_t* occ, std::vector<float>& pz_buf) {
  const int64_t Z = g.nz;
  pz_buf.resize(Z);
  float* __restrict pz = pz_buf.data();
  for (int64_t k = 0; k < Z; ++k) pz[k] = origin[2] + (static_cast<float>(k) + 0.5f) * cell;
  bool padded = false;  // a padding slot's FAR is in the minimum
  for (int64_t m = 0; m < nb; ++m) padded |= !box_valid[m];
  for (int64_t m = 0; m < nc; ++m) padded |= !cyl_valid[m];
  const uint8_t start = padded && far < inflate;
  for (int64_t i = 0; i < g.nx; ++i) {
    const float px = origin[0] + (static_cast<float>(i) + 0.5f) * cell;
    for (int64_t j = 0; j < g.ny; ++j) {
      const float py = origin[1] + (static_cast<float>(j) + 0.5f) * cell;
      uint8_t* __restrict o = occ + (i * g.ny + j) * Z;
      for (int64_t k = 0; k < Z; ++k) o[k] = start;
      for (int64_t m = 0; m < nb; ++m) {
        if (!box_valid[m]) continue;
        const float* q = box + 8 * m;  // cx cy cz cos sin hx hy hz
        const float d0 = px - q[0], d1 = py - q[1];
        const float q0 = q[3] * d0 + q[4] * d1;
        const float q1 = (-q[4]) * d0 + q[3] * d1;
        const float e0 = std::fabs(q0) - q[5], e1 = std::fabs(q1) - q[6];
        const float e01 = vmax(e0, e1), m0 = vmax(e0, 0.0f), m1 = vmax(e1, 0.0f);
        const float sq01 = m0 * m0 + m1 * m1;
        if (e01 > 0.0f && !(norm_sq_rooted(sq01, tiny) < inflate)) continue;
        const float cz = q[2], hz = q[7];
        for (int64_t k = 0; k < Z; ++k) {
          const float e2 = std::fabs(pz[k] - cz) - hz;
          const float m2 = vmax(e2, 0.0f);
          const float sd = norm_sq_rooted(sq01 + m2 * m2, tiny) + vmin(vmax(e01, e2), 0.0f);
          o[k] |= sd < inflate;
        }
      }
      for (int64_t m = 0; m < nc; ++m) {
        if (!cyl_valid[m]) continue;
        const float* q = cyl + 5 * m;  // cx cy r zc hz
        const float dx = px - q[0], dy = py - q[1];
        const float er = norm_sq_rooted(dx * dx + dy * dy, tiny) - q[2];
        const float mr = vmax(er, 0.0f), sqr = mr * mr;
        if (er > 0.0f && !(norm_sq_rooted(sqr, tiny) < inflate)) continue;
        const float zc = q[3], hz = q[4];
        for (int64_t k = 0; k < Z; ++k) {
          const float ez = std::fabs(pz[k] - zc) - hz;
          const float mz = vmax(ez, 0.0f);
          const float sd = norm_sq_rooted(sqr + mz * mz, tiny) + vmin(vmax(er, ez), 0.0f);
          o[k] |= sd < inflate;
        }
      }
    }
  }
}

ffi::Error Rasterize(ffi::Buffer<ffi::F32> origin, ffi::Buffer<ffi::F32> box,
                     ffi::Buffer<ffi::PRED> box_valid, ffi::Buffer<ffi::F32> cyl,
                     ffi::Buffer<ffi::PRED> cyl_valid, ffi::Buffer<ffi::F32> cell_inflate,
                     float far, float tiny, ffi::ResultBuffer<ffi::PRED> occupied) {
  Batched shape;
  if (!batched_grid(*occupied, &shape))
    return ffi::Error::InvalidArgument("occupied must be [..., X, Y, Z]");
  const int64_t batch = shape.batch;
  const auto bd = box_valid.dimensions(), cd = cyl_valid.dimensions();
  const int64_t nb = bd.size() ? bd[bd.size() - 1] : 0, nc = cd.size() ? cd[cd.size() - 1] : 0;
  if (static_cast<int64_t>(origin.element_count()) != 3 * batch ||
      static_cast<int64_t>(box.element_count()) != 8 * nb * batch ||
      static_cast<int64_t>(box_valid.element_count()) != nb * batch ||
      static_cast<int64_t>(cyl.element_count()) != 5 * nc * batch ||
      static_cast<int64_t>(cyl_valid.element_count()) != nc * batch ||
      static_cast<int64_t>(cell_inflate.element_count()) != 2 * batch)
    return ffi::Error::InvalidArgument("rasterize: inputs must share the output's batch");
  thread_local std::vector<float> pz;
  const auto* bv = reinterpret_cast<const uint8_t*>(box_valid.typed_data());
  const auto* cv = reinterpret_cast<const uint8_t*>(cyl_valid.typed_data());
  auto* out = reinterpret_cast<uint8_t*>(occupied->typed_data());
  for (int64_t b = 0; b < batch; ++b) {
    const float* ci = cell_inflate.typed_data() + 2 * b;
    rasterize_one(origin.typed_data() + 3 * b, box.typed_data() + 8 * nb * b, bv + nb * b, nb,
                  cyl.typed_data() + 5 * nc * b, cv + nc * b, nc, ci[0], ci[1], far, tiny,
                  shape.g, out + shape.n * b, pz);
  }
  return ffi::Error::Success();
}

// The point nearest the obstacles (JAX: geometry.signed_distance at each point, then argmin and
// min, as segment_obstacle_closest takes its start): the first point of least signed distance
// and that distance, over the valid boxes and cylinders (FAR where a padding slot exists), with
// the float32 operations of geometry._box and geometry._cylinder, each product rounded (as
// Rasterize). Each primitive has a lower bound of its distance over all the points:
// |centre - segment| - the radius of its bounding sphere - the points' largest distance from the
// segment of the first and last point - a margin far above float32 round-off. A primitive whose
// bound is >= the least distance found so far is farther than that from every point, so it
// cannot change the least distance or which points attain it: it is skipped. The primitive of
// least bound is visited first (a small least distance early skips the most), then the rest.
//   Inputs  points  f32[..., S, 3]     box, box_valid, cyl, cyl_valid as Rasterize's
//   Attrs   far, tiny as Rasterize's
//   Outputs index  s32[...]            distance  f32[...]

GF_INLINE float box_distance(float px, float py, float pz, const float* q, float tiny) {
  const float d0 = px - q[0], d1 = py - q[1], d2 = pz - q[2];
  const float q0 = q[3] * d0 + q[4] * d1;
  const float q1 = (-q[4]) * d0 + q[3] * d1;
  const float e0 = std::fabs(q0) - q[5], e1 = std::fabs(q1) - q[6], e2 = std::fabs(d2) - q[7];
  const float m0 = vmax(e0, 0.0f), m1 = vmax(e1, 0.0f), m2 = vmax(e2, 0.0f);
  return norm_sq_rooted(m0 * m0 + m1 * m1 + m2 * m2, tiny) + vmin(vmax(vmax(e0, e1), e2), 0.0f);
}

GF_INLINE float cylinder_distance(float px, float py, float pz, const float* q, float tiny) {
  const float dx = px - q[0], dy = py - q[1];
  const float er = norm_sq_rooted(dx * dx + dy * dy, tiny) - q[2];
  const float ez = std::fabs(pz - q[3]) - q[4];
  const float mr = vmax(er, 0.0f), mz = vmax(ez, 0.0f);
  return norm_sq_rooted(mr * mr + mz * mz, tiny) + vmin(vmax(er, ez), 0.0f);
}

// Distance from c to the segment a + u ab, u in [0, 1] (inv_len2 = 1 / |ab|^2, 0 for a point;
// float: an ingredient of a bound with a margin far above its round-off).
GF_INLINE float segment_distance(const float* c, const float* a, const float* ab, float inv_len2) {
  const float dot = (c[0] - a[0]) * ab[0] + (c[1] - a[1]) * ab[1] + (c[2] - a[2]) * ab[2];
  const float u = std::clamp(dot * inv_len2, 0.0f, 1.0f);
  const float x = c[0] - (a[0] + u * ab[0]), y = c[1] - (a[1] + u * ab[1]),
              z = c[2] - (a[2] + u * ab[2]);
  return std::sqrt(x * x + y * y + z * z);
}

struct Candidate {
  float bound;
  int32_t index;  // >= 0: box, < 0: cylinder ~index
};

GF_CLONES void nearest_sample_one(const float* pts, int64_t n, const float* box,
                                    const uint8_t* box_valid, int64_t nb, const float* cyl,
                                    const uint8_t* cyl_valid, int64_t nc, float far, float tiny,
                                    int32_t* index, float* distance, std::vector<float>& xyz,
                                    std::vector<Candidate>& order) {
  xyz.resize(4 * n);
  float* __restrict x = xyz.data();
  float* __restrict y = x + n;
  float* __restrict z = y + n;
  float scale = 1.0f;  // the largest magnitude of the coordinates involved (for the margin)
  for (int64_t i = 0; i < n; ++i) {
    x[i] = pts[3 * i], y[i] = pts[3 * i + 1], z[i] = pts[3 * i + 2];
    scale = std::max({scale, std::fabs(x[i]), std::fabs(y[i]), std::fabs(z[i])});
  }
  const float* a = pts;
  const float* b = pts + 3 * (n - 1);
  const float ab[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  const float len2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
  const float inv_len2 = len2 > 0.0f ? 1.0f / len2 : 0.0f;
  float spread = 0.0f;  // the points' largest distance from the segment a -> b
  for (int64_t i = 1; i + 1 < n; ++i)
    spread = std::max(spread, segment_distance(pts + 3 * i, a, ab, inv_len2));
  bool padded = false;
  order.clear();
  for (int64_t m = 0; m < nb; ++m) {
    if (!box_valid[m]) {
      padded = true;
      continue;
    }
    const float* q = box + 8 * m;
    const float radius = std::sqrt(q[5] * q[5] + q[6] * q[6] + q[7] * q[7]);
    scale = std::max({scale, std::fabs(q[0]), std::fabs(q[1]), std::fabs(q[2]), radius});
    order.push_back({segment_distance(q, a, ab, inv_len2) - radius, static_cast<int32_t>(m)});
  }
  for (int64_t m = 0; m < nc; ++m) {
    if (!cyl_valid[m]) {
      padded = true;
      continue;
    }
    const float* q = cyl + 5 * m;
    const float centre[3] = {q[0], q[1], q[3]};
    const float radius = std::sqrt(q[2] * q[2] + q[4] * q[4]);
    scale = std::max({scale, std::fabs(q[0]), std::fabs(q[1]), std::fabs(q[3]), radius});
    order.push_back({segment_distance(centre, a, ab, inv_len2) - radius, ~static_cast<int32_t>(m)});
  }
  // float32 round-off of a distance over coordinates of this size is ~1e-6 scale
  const float margin = spread + 1e-4f * scale;
  float* __restrict least = x + 3 * n;  // per point, over the primitives visited
  const float start = padded ? far : kInf;
  for (int64_t i = 0; i < n; ++i) least[i] = start;
  float best = start;  // the least of least
  auto visit = [&](const Candidate& cand) __attribute__((always_inline)) {
    if (cand.index >= 0) {
      const float* q = box + 8 * cand.index;
      for (int64_t i = 0; i < n; ++i)
        least[i] = vmin(least[i], box_distance(x[i], y[i], z[i], q, tiny));
    } else {
      const float* q = cyl + 5 * ~cand.index;
      for (int64_t i = 0; i < n; ++i)
        least[i] = vmin(least[i], cylinder_distance(x[i], y[i], z[i], q, tiny));
    }
    for (int64_t i = 0; i < n; ++i) best = vmin(best, least[i]);
  };
  // the least bound first, then the rest in order, each unless its bound rules it out
  size_t nearest = 0;
  for (size_t c = 1; c < order.size(); ++c)
    if (order[c].bound < order[nearest].bound) nearest = c;
  for (size_t c = 0; c < order.size(); ++c) {
    const size_t at = c == 0 ? nearest : (c == nearest ? 0 : c);
    if (order[at].bound - margin < best) visit(order[at]);
  }
  int32_t first = 0;  // the first point at the least distance (jnp.argmin)
  while (least[first] != best) ++first;
  *index = first;
  *distance = best;
}

ffi::Error NearestSample(ffi::Buffer<ffi::F32> points, ffi::Buffer<ffi::F32> box,
                         ffi::Buffer<ffi::PRED> box_valid, ffi::Buffer<ffi::F32> cyl,
                         ffi::Buffer<ffi::PRED> cyl_valid, float far, float tiny,
                         ffi::ResultBuffer<ffi::S32> index, ffi::ResultBuffer<ffi::F32> distance) {
  const Broadcast out(distance->dimensions(), 0);
  const Broadcast p_in(points.dimensions(), 2), b_in(box.dimensions(), 2),
      bv_in(box_valid.dimensions(), 1), c_in(cyl.dimensions(), 2), cv_in(cyl_valid.dimensions(), 1);
  for (const Broadcast* in : {&p_in, &b_in, &bv_in, &c_in, &cv_in})
    if (!in->fits(out)) return ffi::Error::InvalidArgument("nearest_sample: leading dims differ");
  const auto pd = points.dimensions(), bd = box.dimensions(), cd = cyl.dimensions();
  const int64_t n = pd[pd.size() - 2], nb = bd[bd.size() - 2], nc = cd[cd.size() - 2];
  if (n < 1) return ffi::Error::InvalidArgument("nearest_sample: no points");
  thread_local std::vector<float> xyz;
  thread_local std::vector<Candidate> order;
  const auto* bv = reinterpret_cast<const uint8_t*>(box_valid.typed_data());
  const auto* cv = reinterpret_cast<const uint8_t*>(cyl_valid.typed_data());
  for (int64_t e = 0; e < out.count; ++e)
    nearest_sample_one(points.typed_data() + 3 * n * p_in.index(e, out), n,
                       box.typed_data() + 8 * nb * b_in.index(e, out), bv + nb * bv_in.index(e, out),
                       nb, cyl.typed_data() + 5 * nc * c_in.index(e, out),
                       cv + nc * cv_in.index(e, out), nc, far, tiny, index->typed_data() + e,
                       distance->typed_data() + e, xyz, order);
  return ffi::Error::Success();
}

// apf.flock_neighbours for one flock: d2[i][j] = (dx*dx + dy*dy) + dz*dz with d = pos[j] -
// pos[i] (XLA's sum over the size-3 axis, no FMA), d2[i][i] = inf, then k rounds of argmin (the
// first least value, as jnp.argmin for values without NaN) that set the picked entry to inf.
void flock_neighbours_one(const float* pos, int64_t m, int32_t k, float* d2, int32_t* out) {
  for (int64_t i = 0; i < m; ++i) {
    const float* pi = pos + 3 * i;
    float* row = d2 + m * i;
    for (int64_t j = 0; j < m; ++j) {
      const float* pj = pos + 3 * j;
      const float dx = pj[0] - pi[0], dy = pj[1] - pi[1], dz = pj[2] - pi[2];
      row[j] = j == i ? kInf : (dx * dx + dy * dy) + dz * dz;
    }
    for (int32_t r = 0; r < k; ++r) {
      int64_t pick = 0;
      for (int64_t j = 1; j < m; ++j)
        if (row[j] < row[pick]) pick = j;
      row[pick] = kInf;
      out[k * i + r] = static_cast<int32_t>(pick);
    }
  }
}

ffi::Error FlockNeighbours(ffi::Buffer<ffi::F32> pos, int32_t k, ffi::ResultBuffer<ffi::S32> out) {
  const auto pd = pos.dimensions();
  const size_t nd = pd.size();
  if (nd < 2 || pd[nd - 1] != 3)
    return ffi::Error::InvalidArgument("flock_neighbours: pos [..., M, 3]");
  const int64_t m = pd[nd - 2];
  if (k < 0 || k >= m) return ffi::Error::InvalidArgument("flock_neighbours: k not in [0, M)");
  const int64_t flocks = m > 0 ? static_cast<int64_t>(pos.element_count()) / (3 * m) : 0;
  thread_local std::vector<float> d2;
  d2.resize(m * m);
  for (int64_t f = 0; f < flocks; ++f)
    flock_neighbours_one(pos.typed_data() + 3 * m * f, m, k, d2.data(),
                         out->typed_data() + k * m * f);
  return ffi::Error::Success();
}

}  // namespace

// Each line-of-sight form on its own, for the tests (ctypes, outside XLA): visible[i] = 1 or 0
// for segment agent[i] -> target[i] (cell coordinates [count, 3]) with skip[i], by `form`
// (0 one sample at a time, 1 AVX2, 2 AVX-512) with samples `fused` or not; returns 0, or -1
// where this CPU cannot run the form.
extern "C" int32_t GoflockLineOfSightForm(int32_t form, int32_t fused, const uint8_t* free,
                                          int64_t nx, int64_t ny, int64_t nz, const float* agent,
                                          const float* target, const float* skip, int64_t count,
                                          const float* t, int64_t n_samples, uint8_t* visible) {
  const Grid g{nx, ny, nz};
  if (!form_supported(form, g)) return -1;
  for (int64_t i = 0; i < count; ++i)
    visible[i] = los(form, free, g, agent + 3 * i, target + 3 * i, skip[i], t, n_samples,
                     fused != 0);
  return 0;
}

// line_of_sight_clear on its own, for the tests (ctypes): visible[i] for segment agent[i] ->
// target[i] with skip[i], walked by the clearance grid `clear` of `free`.
extern "C" void GoflockLineOfSightClear(int32_t fused, const uint8_t* free, const uint8_t* clear,
                                        int64_t nx, int64_t ny, int64_t nz, const float* agent,
                                        const float* target, const float* skip, int64_t count,
                                        const float* t, int64_t n_samples, uint8_t* visible) {
  const Grid g{nx, ny, nz};
  for (int64_t i = 0; i < count; ++i)
    visible[i] = line_of_sight_clear(free, clear, g, agent + 3 * i, target + 3 * i, skip[i], t,
                                     n_samples, fused != 0);
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockSweepToFixedPoint, SweepToFixedPoint,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Attr<int32_t>("max_rounds")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockDescendPath, DescendPath,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockDescendPathSteps, DescendPathSteps,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::U8>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockDescentSteps, DescentSteps,
                              ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::U8>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockDilateCube3, DilateCube3,
                              ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::PRED>>().Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockFirstHidden, FirstHidden,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Attr<int32_t>("fused")
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockFirstHiddenClear, FirstHiddenClear,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::U8>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Attr<int32_t>("fused")
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockClearance, Clearance,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Attr<int32_t>("cap")
                                  .Ret<ffi::Buffer<ffi::U8>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockNearestVoxels, NearestVoxels,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockNearestSample, NearestSample,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Attr<float>("far")
                                  .Attr<float>("tiny")
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockRasterize, Rasterize,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("far")
                                  .Attr<float>("tiny")
                                  .Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoflockFlockNeighbours, FlockNeighbours,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int32_t>("k")
                                  .Ret<ffi::Buffer<ffi::S32>>());

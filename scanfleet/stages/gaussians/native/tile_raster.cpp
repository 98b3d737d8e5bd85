// Compiled CPU backend of scanfleet's tile rasterizer: EWA projection, tile binning and compositing,
// forward and backward, for float and double. Plain C++17 + OpenMP behind a C ABI (loaded with ctypes
// by scanfleet/stages/gaussians/native.py, which owns the tensors; every pointer here is borrowed).
//
// The image model is the one documented in rasterize.py (classic 3DGS): alpha = min(0.999, o exp(-sigma)),
// pairs with alpha < 1/255 skipped, front-to-back compositing in camera-z order, a pixel stops before the
// pair that would take its transmittance to 1e-4 or below. The forward keeps per pixel only the final
// transmittance and the number of pairs it visited; the backward walks each tile back to front and
// recovers T before every pair by dividing by (1 - alpha) (as gsplat does), so nothing per pair is stored.
//
// Parallelism: OpenMP over tiles; inside a tile the loops run over its pixels and are written to vectorise
// (SIMD over pixels). The forward schedules tiles dynamically (they differ a lot in work; each writes only its
// own pixels). The backward accumulates the per-Gaussian gradients in one buffer per thread, reduced at the end
// in thread order (no atomics), and deals tiles out round-robin (static, 1): which thread adds which tile must
// not depend on timing, or the float sums, and through them the whole run, would differ between two runs.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <type_traits>
#include <vector>

#include <omp.h>

namespace {

constexpr double kAlphaThreshold = 1.0 / 255.0;
constexpr double kMaxAlpha = 0.999;
constexpr double kTransmittanceEps = 1e-4;
constexpr double kEps2d = 0.3;
constexpr int kMaxTilePixels = 256;  // tile_size <= 16
constexpr int kPackedWidth = 10;     // u, v, a, b, c, opacity, r, g, b, z


template <typename T>
struct Camera {
  T rot[9];  // world-to-camera rotation, row major
  T trans[3];
  T fx, fy, cx, cy;
  T lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;
  int width, height;
  Camera(const T* viewmat, const T* K, int w, int h) : width(w), height(h) {
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) rot[3 * r + c] = viewmat[4 * r + c];
      trans[r] = viewmat[4 * r + 3];
    }
    fx = K[0];
    fy = K[4];
    cx = K[2];
    cy = K[5];
    const T tan_fovx = T(0.5) * w / fx, tan_fovy = T(0.5) * h / fy;
    lim_x_pos = (w - cx) / fx + T(0.3) * tan_fovx;
    lim_x_neg = cx / fx + T(0.3) * tan_fovx;
    lim_y_pos = (h - cy) / fy + T(0.3) * tan_fovy;
    lim_y_neg = cy / fy + T(0.3) * tan_fovy;
  }
};

// Rotation matrix (row major) of a normalised quaternion (w, x, y, z).
template <typename T>
inline void quat_to_rot(const T q[4], T R[9]) {
  const T w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
}

// Everything the projection of one Gaussian computes that its backward needs again.
template <typename T>
struct ProjectionTerms {
  T p[3];        // camera-frame mean
  T qn[4];       // normalised quaternion
  T qnorm;
  T R[9];        // rotation of the Gaussian
  T M[6];        // J W (2 x 3)
  T Tm[6];       // J W R S (2 x 3)
  T c00, c01, c11, det;
  T tx_clamped, ty_clamped;  // clamp(x / z), clamp(y / z)
  bool x_free, y_free;       // the clamp is not active
};

template <typename T>
inline void project_one(const Camera<T>& cam, const T* m, const T* q, const T* s, ProjectionTerms<T>& t) {
  for (int r = 0; r < 3; ++r)
    t.p[r] = cam.rot[3 * r] * m[0] + cam.rot[3 * r + 1] * m[1] + cam.rot[3 * r + 2] * m[2] + cam.trans[r];
  const T x = t.p[0], y = t.p[1], z = t.p[2];
  const T inv_z = T(1) / z;
  const T xz = x * inv_z, yz = y * inv_z;
  t.tx_clamped = std::min(std::max(xz, -cam.lim_x_neg), cam.lim_x_pos);
  t.ty_clamped = std::min(std::max(yz, -cam.lim_y_neg), cam.lim_y_pos);
  t.x_free = (xz > -cam.lim_x_neg) && (xz < cam.lim_x_pos);
  t.y_free = (yz > -cam.lim_y_neg) && (yz < cam.lim_y_pos);
  const T j00 = cam.fx * inv_z, j02 = -cam.fx * t.tx_clamped * inv_z;
  const T j11 = cam.fy * inv_z, j12 = -cam.fy * t.ty_clamped * inv_z;
  for (int c = 0; c < 3; ++c) {
    t.M[c] = j00 * cam.rot[c] + j02 * cam.rot[6 + c];
    t.M[3 + c] = j11 * cam.rot[3 + c] + j12 * cam.rot[6 + c];
  }
  t.qnorm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  for (int k = 0; k < 4; ++k) t.qn[k] = q[k] / t.qnorm;
  quat_to_rot(t.qn, t.R);
  for (int r = 0; r < 2; ++r)
    for (int c = 0; c < 3; ++c)
      t.Tm[3 * r + c] = (t.M[3 * r] * t.R[c] + t.M[3 * r + 1] * t.R[3 + c] + t.M[3 * r + 2] * t.R[6 + c]) * s[c];
  t.c00 = t.Tm[0] * t.Tm[0] + t.Tm[1] * t.Tm[1] + t.Tm[2] * t.Tm[2] + T(kEps2d);
  t.c01 = t.Tm[0] * t.Tm[3] + t.Tm[1] * t.Tm[4] + t.Tm[2] * t.Tm[5];
  t.c11 = t.Tm[3] * t.Tm[3] + t.Tm[4] * t.Tm[4] + t.Tm[5] * t.Tm[5] + T(kEps2d);
  t.det = t.c00 * t.c11 - t.c01 * t.c01;
}

// ---------------------------------------------------------------------------------------------------
// Projection
// ---------------------------------------------------------------------------------------------------

// geom (n, 6): u, v, conic a, b, c, camera z; bounds (n, 4) inclusive pixel bbox (col_min, col_max, row_min,
// row_max) of the alpha >= 1/255 ellipse; radius (n,); visible (n,) 1 for Gaussians that reach the image.
template <typename T>
void project_forward(int64_t n, const T* means, const T* quats, const T* scales, const T* opacities, const T* viewmat,
                     const T* K, int width, int height, T near_plane, T far_plane, T* geom, int32_t* bounds,
                     int32_t* radius, uint8_t* visible, int nthreads) {
  const Camera<T> cam(viewmat, K, width, height);
#pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t i = 0; i < n; ++i) {
    visible[i] = 0;
    radius[i] = 0;
    T* g = geom + 6 * i;
    for (int k = 0; k < 6; ++k) g[k] = 0;
    const T* m = means + 3 * i;
    const T z = cam.rot[6] * m[0] + cam.rot[7] * m[1] + cam.rot[8] * m[2] + cam.trans[2];
    const T op = opacities[i];
    if (!(z > near_plane && z < far_plane && op >= T(kAlphaThreshold))) continue;
    ProjectionTerms<T> t;
    project_one(cam, m, quats + 4 * i, scales + 3 * i, t);
    const T inv_det = T(1) / t.det;
    const T u = cam.fx * t.p[0] / t.p[2] + cam.cx, v = cam.fy * t.p[1] / t.p[2] + cam.cy;
    g[0] = u;
    g[1] = v;
    g[2] = t.c11 * inv_det;
    g[3] = -t.c01 * inv_det;
    g[4] = t.c00 * inv_det;
    g[5] = t.p[2];
    const T extent = std::sqrt(T(2) * std::max(std::log(op / T(kAlphaThreshold)), T(0)));
    const T rx = extent * std::sqrt(t.c00), ry = extent * std::sqrt(t.c11);
    const T col_min = std::max(std::ceil(u - rx - T(0.5)), T(0));
    const T col_max = std::min(std::floor(u + rx - T(0.5)), T(width - 1));
    const T row_min = std::max(std::ceil(v - ry - T(0.5)), T(0));
    const T row_max = std::min(std::floor(v + ry - T(0.5)), T(height - 1));
    if (!(col_min <= col_max && row_min <= row_max && inv_det > 0)) continue;
    bounds[4 * i] = static_cast<int32_t>(col_min);
    bounds[4 * i + 1] = static_cast<int32_t>(col_max);
    bounds[4 * i + 2] = static_cast<int32_t>(row_min);
    bounds[4 * i + 3] = static_cast<int32_t>(row_max);
    radius[i] = static_cast<int32_t>(std::ceil(std::max(rx, ry)));
    visible[i] = 1;
  }
}

// Conservative frustum cull on raw map parameters: the ids (ascending) of Gaussians whose centre z lies in
// (near, far) and whose alpha >= 1/255 ellipse may reach the image, from means (n, 3) and log_scales (n, 3) alone.
// The bound: the projected 2D covariance is at most |J|_F^2 s_max^2 + 0.3 (|J|_F with the frustum clamp), and an
// opacity <= 1 puts alpha >= 1/255 within 3.33 standard deviations. Returns how many ids were written.
template <typename T>
int64_t cull_frustum(int64_t n, const T* means, const T* log_scales, const T* viewmat, const T* K, int width, int height,
                     T near_plane, T far_plane, int64_t* ids) {
  const Camera<T> cam(viewmat, K, width, height);
  int64_t count = 0;
  for (int64_t i = 0; i < n; ++i) {
    const T* m = means + 3 * i;
    const T z = cam.rot[6] * m[0] + cam.rot[7] * m[1] + cam.rot[8] * m[2] + cam.trans[2];
    if (!(z > near_plane && z < far_plane)) continue;
    const T x = cam.rot[0] * m[0] + cam.rot[1] * m[1] + cam.rot[2] * m[2] + cam.trans[0];
    const T y = cam.rot[3] * m[0] + cam.rot[4] * m[1] + cam.rot[5] * m[2] + cam.trans[1];
    const T inv_z = T(1) / z;
    const T tx = std::min(std::max(x * inv_z, -cam.lim_x_neg), cam.lim_x_pos);
    const T ty = std::min(std::max(y * inv_z, -cam.lim_y_neg), cam.lim_y_pos);
    const T* ls = log_scales + 3 * i;
    const T s_max = std::exp(std::max(ls[0], std::max(ls[1], ls[2])));
    const T jac2 = (cam.fx * cam.fx * (1 + tx * tx) + cam.fy * cam.fy * (1 + ty * ty)) * inv_z * inv_z;
    const T radius = T(3.34) * std::sqrt(jac2 * s_max * s_max + T(kEps2d)) + T(1);
    const T u = cam.fx * x * inv_z + cam.cx, v = cam.fy * y * inv_z + cam.cy;
    if (u + radius < 0 || u - radius > width || v + radius < 0 || v - radius > height) continue;
    ids[count++] = i;
  }
  return count;
}

// grad_geom (n, 6) -> grad_means (n, 3), grad_quats (n, 4), grad_scales (n, 3) (written, not accumulated).
template <typename T>
void project_backward(int64_t n, const T* means, const T* quats, const T* scales, const T* viewmat, const T* K, int width,
                      int height, const uint8_t* visible, const T* grad_geom, T* grad_means, T* grad_quats, T* grad_scales,
                      int nthreads) {
  const Camera<T> cam(viewmat, K, width, height);
#pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t i = 0; i < n; ++i) {
    T* gm = grad_means + 3 * i;
    T* gq = grad_quats + 4 * i;
    T* gs = grad_scales + 3 * i;
    for (int k = 0; k < 3; ++k) gm[k] = gs[k] = 0;
    for (int k = 0; k < 4; ++k) gq[k] = 0;
    if (!visible[i]) continue;
    const T* s = scales + 3 * i;
    ProjectionTerms<T> t;
    project_one(cam, means + 3 * i, quats + 4 * i, s, t);
    const T* gg = grad_geom + 6 * i;
    const T x = t.p[0], y = t.p[1], z = t.p[2];
    const T inv_z = T(1) / z;
    // conic = inverse of the 2D covariance C: dL/dC = -Q G Q with Q the conic and G = dL/dQ (b counts twice).
    const T inv_det = T(1) / t.det;
    const T qa = t.c11 * inv_det, qb = -t.c01 * inv_det, qc = t.c00 * inv_det;
    const T ga = gg[2], gb = T(0.5) * gg[3], gc = gg[4];
    // Q G
    const T qg00 = qa * ga + qb * gb, qg01 = qa * gb + qb * gc;
    const T qg10 = qb * ga + qc * gb, qg11 = qb * gb + qc * gc;
    const T dc00 = -(qg00 * qa + qg01 * qb);
    const T dc01 = -(qg00 * qb + qg01 * qc);  // (dL/dC)_01 = (dL/dC)_10
    const T dc11 = -(qg10 * qb + qg11 * qc);
    // C = Tm Tm^T (+ eps): dL/dTm = 2 Gs Tm with Gs = [[dc00, dc01], [dc01, dc11]].
    T dTm[6];
    for (int c = 0; c < 3; ++c) {
      dTm[c] = T(2) * (dc00 * t.Tm[c] + dc01 * t.Tm[3 + c]);
      dTm[3 + c] = T(2) * (dc01 * t.Tm[c] + dc11 * t.Tm[3 + c]);
    }
    // Tm = M R S: dL/dM = dTm (R S)^T; dL/d(RS) = M^T dTm.
    T RS[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) RS[3 * r + c] = t.R[3 * r + c] * s[c];
    T dM[6];
    for (int r = 0; r < 2; ++r)
      for (int c = 0; c < 3; ++c)
        dM[3 * r + c] = dTm[3 * r] * RS[3 * c] + dTm[3 * r + 1] * RS[3 * c + 1] + dTm[3 * r + 2] * RS[3 * c + 2];
    T dR[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) {
        const T drs = t.M[r] * dTm[c] + t.M[3 + r] * dTm[3 + c];
        dR[3 * r + c] = drs * s[c];
        gs[c] += drs * t.R[3 * r + c];
      }
    // R(q) with q normalised.
    const T w = t.qn[0], qx = t.qn[1], qy = t.qn[2], qz = t.qn[3];
    T dqn[4];
    dqn[0] = 2 * (-qz * dR[1] + qy * dR[2] + qz * dR[3] - qx * dR[5] - qy * dR[6] + qx * dR[7]);
    dqn[1] = 2 * (qy * dR[1] + qz * dR[2] + qy * dR[3] - 2 * qx * dR[4] - w * dR[5] + qz * dR[6] + w * dR[7] - 2 * qx * dR[8]);
    dqn[2] = 2 * (-2 * qy * dR[0] + qx * dR[1] + w * dR[2] + qx * dR[3] + qz * dR[5] - w * dR[6] + qz * dR[7] - 2 * qy * dR[8]);
    dqn[3] = 2 * (-2 * qz * dR[0] - w * dR[1] + qx * dR[2] + w * dR[3] - 2 * qz * dR[4] + qy * dR[5] + qx * dR[6] + qy * dR[7]);
    const T dot = w * dqn[0] + qx * dqn[1] + qy * dqn[2] + qz * dqn[3];
    for (int k = 0; k < 4; ++k) gq[k] = (dqn[k] - t.qn[k] * dot) / t.qnorm;
    // M = J W: dL/dJ = dM W^T; J00 = fx/z, J02 = -fx tx/z (tx = clamp(x/z)), J11 = fy/z, J12 = -fy ty/z.
    const T dj00 = dM[0] * cam.rot[0] + dM[1] * cam.rot[1] + dM[2] * cam.rot[2];
    const T dj02 = dM[0] * cam.rot[6] + dM[1] * cam.rot[7] + dM[2] * cam.rot[8];
    const T dj11 = dM[3] * cam.rot[3] + dM[4] * cam.rot[4] + dM[5] * cam.rot[5];
    const T dj12 = dM[3] * cam.rot[6] + dM[4] * cam.rot[7] + dM[5] * cam.rot[8];
    T dp[3] = {0, 0, 0};
    const T inv_z2 = inv_z * inv_z;
    dp[2] += -cam.fx * inv_z2 * dj00 - cam.fy * inv_z2 * dj11;
    dp[2] += cam.fx * t.tx_clamped * inv_z2 * dj02 + cam.fy * t.ty_clamped * inv_z2 * dj12;
    const T dtx = -cam.fx * inv_z * dj02, dty = -cam.fy * inv_z * dj12;  // d L / d clamp(x/z), d clamp(y/z)
    if (t.x_free) {
      dp[0] += dtx * inv_z;
      dp[2] -= dtx * x * inv_z2;
    }
    if (t.y_free) {
      dp[1] += dty * inv_z;
      dp[2] -= dty * y * inv_z2;
    }
    // u = fx x / z + cx, v = fy y / z + cy, depth = z.
    dp[0] += gg[0] * cam.fx * inv_z;
    dp[1] += gg[1] * cam.fy * inv_z;
    dp[2] += -gg[0] * cam.fx * x * inv_z2 - gg[1] * cam.fy * y * inv_z2 + gg[5];
    for (int c = 0; c < 3; ++c) gm[c] = cam.rot[c] * dp[0] + cam.rot[3 + c] * dp[1] + cam.rot[6 + c] * dp[2];
  }
}

// ---------------------------------------------------------------------------------------------------
// Tile binning
// ---------------------------------------------------------------------------------------------------

// Exact test: does the alpha >= 1/255 ellipse of a Gaussian reach the rectangle of pixel centres [x0,x1]x[y0,y1]?
template <typename T>
inline bool ellipse_touches(T mx, T my, T a, T b, T c, T level, T x0, T x1, T y0, T y1) {
  if (mx >= x0 && mx <= x1 && my >= y0 && my <= y1) return true;
  T best = INFINITY;
  for (int e = 0; e < 2; ++e) {
    const T dx = (e ? x1 : x0) - mx;
    const T dy = std::min(std::max(-b * dx / c, y0 - my), y1 - my);
    best = std::min(best, T(0.5) * (a * dx * dx + c * dy * dy) + b * dx * dy);
  }
  for (int e = 0; e < 2; ++e) {
    const T dy = (e ? y1 : y0) - my;
    const T dx = std::min(std::max(-b * dy / a, x0 - mx), x1 - mx);
    best = std::min(best, T(0.5) * (a * dx * dx + c * dy * dy) + b * dx * dy);
  }
  return best <= level;
}

// packed (v, 10) visible Gaussians, bounds (v, 4). Writes pair_gaussian (<= capacity) grouped by tile, near to
// far within a tile, tile_offsets / tile_counts (n_tiles,) after the per-tile cap (max_per_tile <= 0: none).
// Returns the number of pairs before the cap, or -1 when capacity is too small. stats[0] = dropped pairs.
template <typename T>
int64_t bin_tiles(int64_t v, const T* packed, const int32_t* bounds, int tile_size, int tiles_x, int tiles_y, int width,
                  int height, int exact, int64_t max_per_tile, int64_t capacity, int32_t* pair_gaussian,
                  int64_t* tile_offsets, int64_t* tile_counts, int64_t* stats) {
  const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
  std::vector<int32_t> order(v);
  if constexpr (std::is_same<T, double>::value) {
    std::iota(order.begin(), order.end(), 0);
    std::stable_sort(order.begin(), order.end(),
                     [packed](int32_t i, int32_t j) { return packed[kPackedWidth * i + 9] < packed[kPackedWidth * j + 9]; });
  } else {
    // Depth order by an LSD radix sort of the bits of z (camera z > 0, so its float bits sort like z), three
    // passes of 11 bits; stable, so equal depths keep index order.
    std::vector<uint64_t> keys(v), tmp(v);
    for (int64_t i = 0; i < v; ++i) {
      const float z = static_cast<float>(packed[kPackedWidth * i + 9]);
      uint32_t zbits;
      std::memcpy(&zbits, &z, sizeof(zbits));
      keys[i] = (static_cast<uint64_t>(zbits) << 32) | static_cast<uint64_t>(i);
    }
    for (int pass = 0; pass < 3; ++pass) {
      const int shift = 32 + 11 * pass;
      std::vector<int64_t> hist(2049, 0);
      for (int64_t i = 0; i < v; ++i) ++hist[((keys[i] >> shift) & 2047) + 1];
      for (int b = 0; b < 2048; ++b) hist[b + 1] += hist[b];
      for (int64_t i = 0; i < v; ++i) tmp[hist[(keys[i] >> shift) & 2047]++] = keys[i];
      keys.swap(tmp);
    }
    for (int64_t i = 0; i < v; ++i) order[i] = static_cast<int32_t>(keys[i] & 0xffffffffu);
  }
  std::vector<int32_t> pair_tile;
  std::vector<int32_t> pair_g;
  pair_tile.reserve(static_cast<size_t>(std::min<int64_t>(capacity, 1 << 24)));
  pair_g.reserve(pair_tile.capacity());
  constexpr int64_t kAhead = 16;  // depth order visits the Gaussians at random: prefetch their rows
  for (int64_t k = 0; k < v; ++k) {
    if (k + kAhead < v) {
      const int32_t ahead = order[k + kAhead];
      __builtin_prefetch(bounds + 4 * ahead);
      __builtin_prefetch(packed + kPackedWidth * static_cast<int64_t>(ahead));
    }
    const int32_t g = order[k];
    const int32_t* bd = bounds + 4 * g;
    const int tx0 = bd[0] / tile_size, tx1 = bd[1] / tile_size, ty0 = bd[2] / tile_size, ty1 = bd[3] / tile_size;
    const bool single = (tx0 == tx1) && (ty0 == ty1);
    if (single) {  // one tile: its pixel bbox lies inside it, nothing to test
      pair_tile.push_back(ty0 * tiles_x + tx0);
      pair_g.push_back(g);
      continue;
    }
    const T* p = packed + kPackedWidth * g;
    const T level = std::log(p[5] / T(kAlphaThreshold));
    for (int ty = ty0; ty <= ty1; ++ty) {
      for (int tx = tx0; tx <= tx1; ++tx) {
        if (exact) {
          const T x0 = T(tx * tile_size) + T(0.5), y0 = T(ty * tile_size) + T(0.5);
          const T x1 = std::min(x0 + T(tile_size - 1), T(width) - T(0.5));
          const T y1 = std::min(y0 + T(tile_size - 1), T(height) - T(0.5));
          if (!ellipse_touches(p[0], p[1], p[2], p[3], p[4], level, x0, x1, y0, y1)) continue;
        }
        pair_tile.push_back(ty * tiles_x + tx);
        pair_g.push_back(g);
      }
    }
  }
  const int64_t m = static_cast<int64_t>(pair_tile.size());
  if (m > capacity) return -1;
  std::vector<int64_t> counts(n_tiles, 0);
  for (int64_t k = 0; k < m; ++k) ++counts[pair_tile[k]];
  int64_t offset = 0;
  for (int64_t t = 0; t < n_tiles; ++t) {
    tile_offsets[t] = offset;
    offset += counts[t];
  }
  std::vector<int64_t> cursor(tile_offsets, tile_offsets + n_tiles);
  for (int64_t k = 0; k < m; ++k) pair_gaussian[cursor[pair_tile[k]]++] = pair_g[k];  // stable: near to far
  int64_t dropped = 0;
  for (int64_t t = 0; t < n_tiles; ++t) {
    int64_t c = counts[t];
    if (max_per_tile > 0 && c > max_per_tile) {
      dropped += c - max_per_tile;
      c = max_per_tile;
    }
    tile_counts[t] = c;
  }
  stats[0] = dropped;
  return m;
}

// Upper bound of the pairs bin_tiles writes: the tiles of every Gaussian's pixel bbox (bounds (v, 4)).
int64_t bbox_pairs(int64_t v, const int32_t* bounds, int tile_size) {
  int64_t total = 0;
  for (int64_t i = 0; i < v; ++i) {
    const int32_t* b = bounds + 4 * i;
    total += static_cast<int64_t>(b[1] / tile_size - b[0] / tile_size + 1) * (b[3] / tile_size - b[2] / tile_size + 1);
  }
  return total;
}

// ---------------------------------------------------------------------------------------------------
// Compositing
// ---------------------------------------------------------------------------------------------------
//
// A tile's pixels are held in fixed-width SIMD vectors (GCC/Clang vector extensions: AVX2 where the
// machine has it, two SSE registers otherwise): pixel k is lane k % L of vector k / L. Auto-vectorising
// the per-pixel loop proved unreliable (GCC 12 kept it scalar: ten times slower), so the lanes are explicit.

template <typename T>
struct Lanes;
template <>
struct Lanes<float> {
  typedef float V __attribute__((vector_size(32)));
  typedef int32_t M __attribute__((vector_size(32)));
  typedef int32_t I;
  static constexpr int L = 8;
};
template <>
struct Lanes<double> {
  typedef double V __attribute__((vector_size(32)));
  typedef int64_t M __attribute__((vector_size(32)));
  typedef int64_t I;
  static constexpr int L = 4;
};

// exp(x) lane-wise for x <= 0: round-to-nearest n = x / ln 2 by the 1.5 * 2^23 trick, exp = 2^n p(r) with a
// Cephes-style degree-5 polynomial (relative error < 2e-7); x below -80 gives exp(-80) (skipped alphas).
inline Lanes<float>::V vexp_neg(Lanes<float>::V x) {
  typedef Lanes<float>::V V;
  typedef Lanes<float>::M M;
  const V lo = V{} - 80.0f;
  x = x > lo ? x : lo;
  const V n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  V r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  V p = V{} + 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const M bits = (__builtin_convertvector(n, M) + 127) << 23;
  return p * reinterpret_cast<const V&>(bits);
}
// The double lanes (tests, float64 gradients) use the library exp: exact, not fast.
inline Lanes<double>::V vexp_neg(Lanes<double>::V x) {
  Lanes<double>::V out;
  for (int i = 0; i < Lanes<double>::L; ++i) out[i] = std::exp(x[i]);
  return out;
}

// Lane sums by halving shuffles (3 steps for 8 floats, 2 for 4 doubles) rather than lane-by-lane extraction.
inline float horizontal_sum(Lanes<float>::V v) {
  v += __builtin_shufflevector(v, v, 4, 5, 6, 7, 0, 1, 2, 3);
  v += __builtin_shufflevector(v, v, 2, 3, 0, 1, 6, 7, 4, 5);
  v += __builtin_shufflevector(v, v, 1, 0, 3, 2, 5, 4, 7, 6);
  return v[0];
}
inline double horizontal_sum(Lanes<double>::V v) {
  v += __builtin_shufflevector(v, v, 2, 3, 0, 1);
  v += __builtin_shufflevector(v, v, 1, 0, 3, 2);
  return v[0];
}

// True when any lane of a comparison mask is set (OR of the four 64-bit words).
template <typename Mask>
inline bool any_lane(Mask m) {
  typedef int64_t W __attribute__((vector_size(32)));
  const W w = reinterpret_cast<const W&>(m);
  return (w[0] | w[1] | w[2] | w[3]) != 0;
}

// A lane vector is skipped when every exponent log(o) - sigma is below this: alpha < 1/255 there for sure
// (the margin keeps lanes that round either way for the exact alpha test after the exp).
constexpr double kSkipLogAlpha = -5.54136;  // log(1/255) = -5.54126, minus 1e-4

template <typename T>
std::vector<T> log_opacities(int64_t v, const T* packed, int nthreads) {
  std::vector<T> out(v);
#pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t i = 0; i < v; ++i) out[i] = std::log(packed[kPackedWidth * i + 5]);
  return out;
}

struct TileGrid {
  int tile_size, tiles_x, tiles_y, width, height;
};

// Tile layout in lanes: row r of a tile is R = tile_size / L vectors, vector q = r * R + c holds columns
// c * L .. c * L + L - 1. So the pixel-centre y is one scalar per row (the exponent costs two FMAs a lane)
// and the x offsets are R vectors shared by every row.
constexpr int kMaxRowVectors = 4;  // tile_size <= 16 with 4 or 8 lanes
constexpr int kMaxVectors = kMaxTilePixels / 4;

template <typename T>
struct TileLayout {
  typedef typename Lanes<T>::V V;
  typedef typename Lanes<T>::M M;
  static constexpr int L = Lanes<T>::L;
  int ts, per_row, n_vec, row0;
  V px[kMaxRowVectors];   // pixel-centre x of each column vector
  M on_image[kMaxVectors];
  int32_t pix_index[kMaxTilePixels];  // image index of lane k (vector k / L, lane k % L), -1 off the image

  TileLayout(const TileGrid& grid, int64_t tile) {
    ts = grid.tile_size;
    per_row = ts / L;
    n_vec = ts * per_row;
    const int col0 = static_cast<int>(tile % grid.tiles_x) * ts;
    row0 = static_cast<int>(tile / grid.tiles_x) * ts;
    for (int c = 0; c < per_row; ++c)
      for (int i = 0; i < L; ++i) px[c][i] = T(col0 + c * L + i) + T(0.5);
    for (int k = 0; k < n_vec * L; ++k) {
      const int row = row0 + k / ts, col = col0 + k % ts;
      const bool on = col < grid.width && row < grid.height;
      on_image[k / L][k % L] = on ? -1 : 0;
      pix_index[k] = on ? row * grid.width + col : -1;
    }
  }
  // Rows [first, last] of the tile that a Gaussian's pixel bbox (int32 x 4) reaches.
  inline void rows(const int32_t* bounds, int& first, int& last) const {
    first = std::max(bounds[2] - row0, 0);
    last = std::min(bounds[3] - row0, ts - 1);
  }
  inline T row_centre(int r) const { return T(row0 + r) + T(0.5); }
};

// acc (H, W, 4) rgb + accumulated depth, t_final (H, W), n_visited (H, W): pairs of the pixel's tile list up to
// and including its last composited one.
template <typename T, int kPerRow>
void composite_forward_impl(const TileGrid grid, int64_t v, const T* packed, const int32_t* bounds,
                            const int32_t* pair_gaussian, const int64_t* tile_offsets, const int64_t* tile_counts, T* acc,
                            T* t_final, int32_t* n_visited, int nthreads) {
  typedef typename Lanes<T>::V V;
  typedef typename Lanes<T>::M M;
  constexpr int L = Lanes<T>::L;
  const int64_t n_tiles = static_cast<int64_t>(grid.tiles_x) * grid.tiles_y;
  const std::vector<T> log_op_all = log_opacities<T>(v, packed, nthreads);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nthreads)
  for (int64_t tile = 0; tile < n_tiles; ++tile) {
    const TileLayout<T> lay(grid, tile);
    constexpr int per_row = kPerRow;
    const int n_vec = lay.n_vec;
    V trans[kMaxVectors], a0[kMaxVectors], a1[kMaxVectors], a2[kMaxVectors], a3[kMaxVectors];
    M done[kMaxVectors], last[kMaxVectors];
    int64_t alive = 0;
    for (int q = 0; q < n_vec; ++q) {
      trans[q] = V{} + T(1);
      a0[q] = a1[q] = a2[q] = a3[q] = V{};
      done[q] = ~lay.on_image[q];
      last[q] = M{};
      for (int i = 0; i < L; ++i) alive += lay.on_image[q][i] != 0;
    }
    const int64_t start = tile_offsets[tile], count = tile_counts[tile];
    const V max_alpha = V{} + T(kMaxAlpha), zero = V{};
    for (int64_t j = 0; j < count && alive > 0; ++j) {
      const int32_t gid = pair_gaussian[start + j];
      if (j + 8 < count) {
        const int32_t ahead = pair_gaussian[start + j + 8];
        __builtin_prefetch(packed + kPackedWidth * static_cast<int64_t>(ahead));
        __builtin_prefetch(bounds + 4 * ahead);
        __builtin_prefetch(log_op_all.data() + ahead);
      }
      const T* g = packed + kPackedWidth * static_cast<int64_t>(gid);
      const T u = g[0], vv = g[1], half_a = T(0.5) * g[2], cb = g[3], half_c = T(0.5) * g[4];
      const T log_op = log_op_all[gid], f0 = g[6], f1 = g[7], f2 = g[8], f3 = g[9];
      V dx[kMaxRowVectors], adx[kMaxRowVectors];
      for (int c = 0; c < per_row; ++c) {
        dx[c] = lay.px[c] - u;
        adx[c] = half_a * dx[c];
      }
      int r0, r1;
      lay.rows(bounds + 4 * gid, r0, r1);  // other rows have alpha < 1/255 everywhere
      const M visited = M{} + static_cast<typename Lanes<T>::I>(j + 1);
      M stops = M{};
      for (int r = r0; r <= r1; ++r) {
        const T dy = lay.row_centre(r) - vv;
        const T row_term = log_op - half_c * dy * dy, bdy = cb * dy;
        for (int c = 0; c < per_row; ++c) {
          const int q = r * per_row + c;
          // log alpha before the clamp: log(o) - sigma, sigma = 0.5 (a dx^2 + c dy^2) + b dx dy
          const V exponent = row_term - dx[c] * (adx[c] + bdy);
          if (!any_lane((exponent >= T(kSkipLogAlpha)) & (done[q] == 0))) continue;
          V alpha = vexp_neg(exponent);
          alpha = alpha < max_alpha ? alpha : max_alpha;
          const V next = trans[q] * (T(1) - alpha);
          const M valid = (done[q] == 0) & (alpha >= T(kAlphaThreshold));
          const M stop = valid & (next <= T(kTransmittanceEps));
          const M take = valid & ~stop;
          const V w = take ? alpha * trans[q] : zero;
          a0[q] += w * f0;
          a1[q] += w * f1;
          a2[q] += w * f2;
          a3[q] += w * f3;
          trans[q] = take ? next : trans[q];
          last[q] = take ? visited : last[q];
          done[q] |= stop;
          stops -= stop;  // +1 per lane that stopped
        }
      }
      for (int i = 0; i < L; ++i) alive -= stops[i];
    }
    for (int k = 0; k < n_vec * L; ++k) {
      const int64_t p = lay.pix_index[k];
      if (p < 0) continue;
      const int q = k / L, i = k % L;
      acc[4 * p] = a0[q][i];
      acc[4 * p + 1] = a1[q][i];
      acc[4 * p + 2] = a2[q][i];
      acc[4 * p + 3] = a3[q][i];
      t_final[p] = trans[q][i];
      n_visited[p] = static_cast<int32_t>(last[q][i]);
    }
  }
}

// Backward of composite_forward: grad_acc (H, W, 4), grad_t_final (H, W) -> grad_packed (v, 10), written.
// Each tile is walked back to front from its last visited pair; T before a pair is T after it / (1 - alpha).
template <typename T, int kPerRow>
void composite_backward_impl(const TileGrid grid, int64_t v, const T* packed, const int32_t* bounds,
                             const int32_t* pair_gaussian, const int64_t* tile_offsets, const T* t_final,
                             const int32_t* n_visited, const T* grad_acc, const T* grad_t_final, T* grad_packed,
                             int nthreads) {
  typedef typename Lanes<T>::V V;
  typedef typename Lanes<T>::M M;
  constexpr int L = Lanes<T>::L;
  const int64_t n_tiles = static_cast<int64_t>(grid.tiles_x) * grid.tiles_y;
  nthreads = std::max(1, nthreads);
  std::vector<T> local(static_cast<size_t>(nthreads - 1) * v * kPackedWidth, T(0));  // thread 0 writes grad_packed
  std::fill(grad_packed, grad_packed + v * kPackedWidth, T(0));
  const std::vector<T> log_op_all = log_opacities<T>(v, packed, nthreads);
#pragma omp parallel num_threads(nthreads)
  {
    const int thread = omp_get_thread_num();
    T* grad = thread == 0 ? grad_packed : local.data() + static_cast<size_t>(thread - 1) * v * kPackedWidth;
#pragma omp for schedule(static, 1)  // not dynamic: the sums must not depend on timing (see the top)
    for (int64_t tile = 0; tile < n_tiles; ++tile) {
      const TileLayout<T> lay(grid, tile);
      constexpr int per_row = kPerRow;
      const int n_vec = lay.n_vec;
      V trans[kMaxVectors], rest[kMaxVectors], g0[kMaxVectors], g1[kMaxVectors], g2[kMaxVectors], g3[kMaxVectors];
      M last[kMaxVectors];
      int32_t max_last = 0;
      for (int k = 0; k < n_vec * L; ++k) {
        const int64_t p = lay.pix_index[k];
        const int q = k / L, i = k % L;
        const bool on = p >= 0;
        trans[q][i] = on ? t_final[p] : T(1);
        g0[q][i] = on ? grad_acc[4 * p] : T(0);
        g1[q][i] = on ? grad_acc[4 * p + 1] : T(0);
        g2[q][i] = on ? grad_acc[4 * p + 2] : T(0);
        g3[q][i] = on ? grad_acc[4 * p + 3] : T(0);
        // the derivative mass behind the current pair: sum of w G.f over later pairs plus T_final dL/dT_final
        rest[q][i] = on ? t_final[p] * grad_t_final[p] : T(0);
        last[q][i] = on ? n_visited[p] : 0;
        max_last = std::max(max_last, on ? n_visited[p] : 0);
      }
      const int64_t start = tile_offsets[tile];
      const V max_alpha = V{} + T(kMaxAlpha), zero = V{};
      for (int32_t j = max_last - 1; j >= 0; --j) {
        const int32_t gid = pair_gaussian[start + j];
        if (j >= 8) {
          const int32_t ahead = pair_gaussian[start + j - 8];
          __builtin_prefetch(packed + kPackedWidth * static_cast<int64_t>(ahead));
          __builtin_prefetch(bounds + 4 * ahead);
          __builtin_prefetch(log_op_all.data() + ahead);
          __builtin_prefetch(grad + kPackedWidth * static_cast<int64_t>(ahead), 1);
        }
        const T* g = packed + kPackedWidth * static_cast<int64_t>(gid);
        const T u = g[0], vv = g[1], ca = g[2], cb = g[3], cc = g[4], op = g[5];
        const T half_a = T(0.5) * ca, half_c = T(0.5) * cc, log_op = log_op_all[gid];
        const T f0 = g[6], f1 = g[7], f2 = g[8], f3 = g[9];
        const M jv = M{} + static_cast<typename Lanes<T>::I>(j);
        V dx[kMaxRowVectors], adx[kMaxRowVectors];
        for (int c = 0; c < per_row; ++c) {
          dx[c] = lay.px[c] - u;
          adx[c] = half_a * dx[c];
        }
        int r0, r1;
        lay.rows(bounds + 4 * gid, r0, r1);
        // Per-lane sums; sigma's derivatives in dy are applied per row (dy is one scalar per row).
        V s_u = zero, s_v = zero, s_a = zero, s_b = zero, s_c = zero, s_op = zero;
        V s_f0 = zero, s_f1 = zero, s_f2 = zero, s_f3 = zero;
        for (int r = r0; r <= r1; ++r) {
          const T dy = lay.row_centre(r) - vv;
          const T row_term = log_op - half_c * dy * dy, bdy = cb * dy;
          V row_dla = zero, row_dla_dx = zero;  // sums over the row of dL/dlog alpha and of dL/dlog alpha * dx
          for (int c = 0; c < per_row; ++c) {
            const int q = r * per_row + c;
            const V exponent = row_term - dx[c] * (adx[c] + bdy);
            if (!any_lane((exponent >= T(kSkipLogAlpha)) & (jv < last[q]))) continue;
            const V raw = vexp_neg(exponent);
            const V alpha = raw < max_alpha ? raw : max_alpha;
            const M valid = (jv < last[q]) & (alpha >= T(kAlphaThreshold));
            const V inv_one_minus = T(1) / (T(1) - alpha);
            const V t_before = valid ? trans[q] * inv_one_minus : trans[q];
            const V w = valid ? alpha * t_before : zero;
            const V gdotf = g0[q] * f0 + g1[q] * f1 + g2[q] * f2 + g3[q] * f3;
            const V d_alpha = t_before * gdotf - rest[q] * inv_one_minus;
            // d L / d log alpha; zero where alpha was clamped (the clamp has no gradient)
            const V dla = (valid & (raw < max_alpha)) ? alpha * d_alpha : zero;
            rest[q] += w * gdotf;
            trans[q] = t_before;
            s_f0 += w * g0[q];
            s_f1 += w * g1[q];
            s_f2 += w * g2[q];
            s_f3 += w * g3[q];
            const V dla_dx = dla * dx[c];
            row_dla += dla;
            row_dla_dx += dla_dx;
            s_a -= dla_dx * dx[c];
          }
          // sigma = 0.5 (a dx^2 + c dy^2) + b dx dy, dx = px - u, dy = py - v; d L / d sigma = -d L / d log alpha
          s_op += row_dla;
          s_u += ca * row_dla_dx + (cb * dy) * row_dla;
          s_v += cb * row_dla_dx + (cc * dy) * row_dla;
          s_b -= dy * row_dla_dx;
          s_c -= (dy * dy) * row_dla;
        }
        T* out = grad + kPackedWidth * static_cast<int64_t>(gid);
        out[0] += horizontal_sum(s_u);
        out[1] += horizontal_sum(s_v);
        out[2] += T(0.5) * horizontal_sum(s_a);
        out[3] += horizontal_sum(s_b);
        out[4] += T(0.5) * horizontal_sum(s_c);
        out[5] += horizontal_sum(s_op) / op;
        out[6] += horizontal_sum(s_f0);
        out[7] += horizontal_sum(s_f1);
        out[8] += horizontal_sum(s_f2);
        out[9] += horizontal_sum(s_f3);
      }
    }
  }
  if (nthreads > 1) {
    const int64_t total = v * kPackedWidth;
#pragma omp parallel for schedule(static) num_threads(nthreads)
    for (int64_t e = 0; e < total; ++e) {
      T sum = grad_packed[e];
      for (int t = 0; t < nthreads - 1; ++t) sum += local[static_cast<size_t>(t) * total + e];
      grad_packed[e] = sum;
    }
  }
}

// tile_size / lanes is a compile-time constant of the kernels (so the per-row loops unroll into registers).
template <typename T>
void composite_forward(const TileGrid grid, int64_t v, const T* packed, const int32_t* bounds,
                       const int32_t* pair_gaussian, const int64_t* tile_offsets, const int64_t* tile_counts, T* acc,
                       T* t_final, int32_t* n_visited, int nthreads) {
  switch (grid.tile_size / Lanes<T>::L) {
    case 1: return composite_forward_impl<T, 1>(grid, v, packed, bounds, pair_gaussian, tile_offsets, tile_counts, acc, t_final, n_visited, nthreads);
    case 2: return composite_forward_impl<T, 2>(grid, v, packed, bounds, pair_gaussian, tile_offsets, tile_counts, acc, t_final, n_visited, nthreads);
    case 4: return composite_forward_impl<T, 4>(grid, v, packed, bounds, pair_gaussian, tile_offsets, tile_counts, acc, t_final, n_visited, nthreads);
    default: return;  // rejected by the caller (native.py accepts tile sizes 8 and 16)
  }
}

template <typename T>
void composite_backward(const TileGrid grid, int64_t v, const T* packed, const int32_t* bounds,
                        const int32_t* pair_gaussian, const int64_t* tile_offsets, const T* t_final,
                        const int32_t* n_visited, const T* grad_acc, const T* grad_t_final, T* grad_packed,
                        int nthreads) {
  switch (grid.tile_size / Lanes<T>::L) {
    case 1: return composite_backward_impl<T, 1>(grid, v, packed, bounds, pair_gaussian, tile_offsets, t_final, n_visited, grad_acc, grad_t_final, grad_packed, nthreads);
    case 2: return composite_backward_impl<T, 2>(grid, v, packed, bounds, pair_gaussian, tile_offsets, t_final, n_visited, grad_acc, grad_t_final, grad_packed, nthreads);
    case 4: return composite_backward_impl<T, 4>(grid, v, packed, bounds, pair_gaussian, tile_offsets, t_final, n_visited, grad_acc, grad_t_final, grad_packed, nthreads);
    default: return;
  }
}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// C ABI (suffix _f32 / _f64)
// ---------------------------------------------------------------------------------------------------

#define SCANFLEET_EXPORT extern "C" __attribute__((visibility("default")))

#define SCANFLEET_INSTANTIATE(T, SUFFIX)                                                                          \
  SCANFLEET_EXPORT void sf_project_forward_##SUFFIX(int64_t n, const T* means, const T* quats, const T* scales,    \
                                                    const T* opacities, const T* viewmat, const T* K, int width,  \
                                                    int height, T near_plane, T far_plane, T* geom,               \
                                                    int32_t* bounds, int32_t* radius, uint8_t* visible,           \
                                                    int nthreads) {                                               \
    project_forward<T>(n, means, quats, scales, opacities, viewmat, K, width, height, near_plane, far_plane, geom, \
                       bounds, radius, visible, nthreads);                                                        \
  }                                                                                                               \
  SCANFLEET_EXPORT void sf_project_backward_##SUFFIX(int64_t n, const T* means, const T* quats, const T* scales,   \
                                                     const T* viewmat, const T* K, int width, int height,          \
                                                     const uint8_t* visible, const T* grad_geom, T* grad_means,    \
                                                     T* grad_quats, T* grad_scales, int nthreads) {                \
    project_backward<T>(n, means, quats, scales, viewmat, K, width, height, visible, grad_geom, grad_means,        \
                        grad_quats, grad_scales, nthreads);                                                       \
  }                                                                                                               \
  SCANFLEET_EXPORT int64_t sf_bin_tiles_##SUFFIX(int64_t v, const T* packed, const int32_t* bounds, int tile_size, \
                                                 int tiles_x, int tiles_y, int width, int height, int exact,      \
                                                 int64_t max_per_tile, int64_t capacity, int32_t* pair_gaussian,  \
                                                 int64_t* tile_offsets, int64_t* tile_counts, int64_t* stats) {   \
    return bin_tiles<T>(v, packed, bounds, tile_size, tiles_x, tiles_y, width, height, exact, max_per_tile,        \
                        capacity, pair_gaussian, tile_offsets, tile_counts, stats);                                \
  }                                                                                                               \
  SCANFLEET_EXPORT void sf_composite_forward_##SUFFIX(int tile_size, int tiles_x, int tiles_y, int width,          \
                                                      int height, int64_t v, const T* packed,                     \
                                                      const int32_t* bounds,                                      \
                                                      const int32_t* pair_gaussian, const int64_t* tile_offsets,  \
                                                      const int64_t* tile_counts, T* acc, T* t_final,             \
                                                      int32_t* n_visited, int nthreads) {                         \
    composite_forward<T>(TileGrid{tile_size, tiles_x, tiles_y, width, height}, v, packed, bounds, pair_gaussian,   \
                         tile_offsets, tile_counts, acc, t_final, n_visited, nthreads);                           \
  }                                                                                                               \
  SCANFLEET_EXPORT void sf_composite_backward_##SUFFIX(int tile_size, int tiles_x, int tiles_y, int width,         \
                                                       int height, int64_t v, const T* packed,                    \
                                                       const int32_t* bounds, const int32_t* pair_gaussian,       \
                                                       const int64_t* tile_offsets,                               \
                                                       const T* t_final, const int32_t* n_visited,                \
                                                       const T* grad_acc, const T* grad_t_final, T* grad_packed,  \
                                                       int nthreads) {                                            \
    composite_backward<T>(TileGrid{tile_size, tiles_x, tiles_y, width, height}, v, packed, bounds, pair_gaussian,  \
                          tile_offsets, t_final, n_visited, grad_acc, grad_t_final, grad_packed, nthreads);        \
  }

#define SCANFLEET_INSTANTIATE_CULL(T, SUFFIX)                                                                     \
  SCANFLEET_EXPORT int64_t sf_cull_frustum_##SUFFIX(int64_t n, const T* means, const T* log_scales,                 \
                                                    const T* viewmat, const T* K, int width, int height,          \
                                                    T near_plane, T far_plane, int64_t* ids) {                    \
    return cull_frustum<T>(n, means, log_scales, viewmat, K, width, height, near_plane, far_plane, ids);          \
  }

SCANFLEET_INSTANTIATE_CULL(float, f32)
SCANFLEET_INSTANTIATE_CULL(double, f64)
SCANFLEET_INSTANTIATE(float, f32)
SCANFLEET_INSTANTIATE(double, f64)

SCANFLEET_EXPORT int64_t sf_bbox_pairs(int64_t v, const int32_t* bounds, int tile_size) {
  return bbox_pairs(v, bounds, tile_size);
}

SCANFLEET_EXPORT int sf_abi_version() { return 5; }

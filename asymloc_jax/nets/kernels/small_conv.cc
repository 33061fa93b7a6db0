// Direct NHWC x HWIO convolution for few-channel CPU layers (XFeat's full-resolution stem).
//
// XLA's CPU convolution (Eigen) is slow when both channel counts are small: an 8-channel
// pixel fills one 8-float AVX register, so this kernel keeps one register per 8 output
// channels per pixel, four pixels at a time, and broadcasts each input value once per
// tap. Output rows are shared between the calling thread and XLA's intra-op pool.
//
// Call (see asymloc_jax/nets/native.py): x [..., H, W, Cin] f32, w [1.., KH, KW, Cin, Cout]
// f32 (leading dims all 1), attrs stride_y, stride_x, pad_top, pad_left;
// result [..., Ho, Wo, Cout] f32, Cout a multiple of 8 up to 40. Out-of-image taps read 0.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <memory>
#include <string>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

typedef float v8 __attribute__((vector_size(32)));

struct Shape {
  int64_t n, h, w, cin, ho, wo, cout, kh, kw, sy, sx, pt, pl;
};

inline v8 load8(const float* p) {
  v8 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

inline void store8(float* p, v8 v) { std::memcpy(p, &v, sizeof(v)); }

// One output row (image n, row oy). NV = Cout / 8 vector registers per pixel.
template <int NV>
void conv_row(const Shape& s, const float* x, const float* w, float* y, int64_t n, int64_t oy) {
  // pixels per register block: NV * PX accumulators + NV weights + 1 broadcast <= 16 YMM
  constexpr int PX = NV == 1 ? 8 : (NV == 2 ? 5 : (NV == 3 ? 4 : (NV == 4 ? 3 : 2)));
  const int64_t cin = s.cin;
  float* yrow = y + ((n * s.ho + oy) * s.wo) * s.cout;
  // columns whose taps all lie inside the image
  int64_t lo = (s.pl + s.sx - 1) / s.sx;
  int64_t hi = (s.w - s.kw + s.pl) / s.sx;  // last interior ox
  hi = std::min(hi, s.wo - 1);
  if (lo > hi) { lo = s.wo; hi = s.wo - 1; }
  auto pixel = [&](int64_t ox) {  // border pixel: every tap checked
    v8 acc[NV] = {};
    for (int64_t ky = 0; ky < s.kh; ++ky) {
      int64_t iy = oy * s.sy - s.pt + ky;
      if (iy < 0 || iy >= s.h) continue;
      for (int64_t kx = 0; kx < s.kw; ++kx) {
        int64_t ix = ox * s.sx - s.pl + kx;
        if (ix < 0 || ix >= s.w) continue;
        const float* xp = x + ((n * s.h + iy) * s.w + ix) * cin;
        const float* wp = w + (ky * s.kw + kx) * cin * s.cout;
        for (int64_t c = 0; c < cin; ++c)
          for (int v = 0; v < NV; ++v) acc[v] += xp[c] * load8(wp + c * s.cout + 8 * v);
      }
    }
    for (int v = 0; v < NV; ++v) store8(yrow + ox * s.cout + 8 * v, acc[v]);
  };
  for (int64_t ox = 0; ox < std::min(lo, s.wo); ++ox) pixel(ox);
  int64_t ox = lo;
  for (; ox + PX - 1 <= hi; ox += PX) {
    v8 acc[PX][NV] = {};
    for (int64_t ky = 0; ky < s.kh; ++ky) {
      int64_t iy = oy * s.sy - s.pt + ky;
      if (iy < 0 || iy >= s.h) continue;
      const float* xr = x + ((n * s.h + iy) * s.w + ox * s.sx - s.pl) * cin;
      for (int64_t kx = 0; kx < s.kw; ++kx) {
        const float* wp = w + (ky * s.kw + kx) * cin * s.cout;
        const float* xp = xr + kx * cin;
        for (int64_t c = 0; c < cin; ++c) {
          v8 wv[NV];
          for (int v = 0; v < NV; ++v) wv[v] = load8(wp + c * s.cout + 8 * v);
          for (int p = 0; p < PX; ++p) {
            float xv = xp[p * s.sx * cin + c];
            for (int v = 0; v < NV; ++v) acc[p][v] += xv * wv[v];
          }
        }
      }
    }
    for (int p = 0; p < PX; ++p)
      for (int v = 0; v < NV; ++v) store8(yrow + (ox + p) * s.cout + 8 * v, acc[p][v]);
  }
  for (; ox < s.wo; ++ox) pixel(ox);
}

template <int NV>
void conv_rows(const Shape& s, const float* x, const float* w, float* y, int64_t r0, int64_t r1) {
  for (int64_t r = r0; r < r1; ++r) conv_row<NV>(s, x, w, y, r / s.ho, r % s.ho);
}

void run_rows(const Shape& s, const float* x, const float* w, float* y, int64_t r0, int64_t r1) {
  switch (s.cout / 8) {
    case 1: return conv_rows<1>(s, x, w, y, r0, r1);
    case 2: return conv_rows<2>(s, x, w, y, r0, r1);
    case 3: return conv_rows<3>(s, x, w, y, r0, r1);
    case 4: return conv_rows<4>(s, x, w, y, r0, r1);
    default: return conv_rows<5>(s, x, w, y, r0, r1);
  }
}

struct Work {
  Shape s;
  const float* x;
  const float* w;
  float* y;
  int64_t rows, chunk, chunks;
  std::atomic<int64_t> next{0}, done{0};
  void drain() {
    for (int64_t c; (c = next.fetch_add(1)) < chunks;) {
      run_rows(s, x, w, y, c * chunk, std::min(rows, (c + 1) * chunk));
      done.fetch_add(1, std::memory_order_release);
    }
  }
};

ffi::Error SmallConv(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                     ffi::ResultBuffer<ffi::F32> y, int64_t stride_y, int64_t stride_x,
                     int64_t pad_top, int64_t pad_left) {
  auto xd = x.dimensions(), wd = w.dimensions(), yd = y->dimensions();
  if (xd.size() < 3 || wd.size() < 4 || yd.size() != xd.size())
    return ffi::Error::InvalidArgument("small_conv: x [..., H, W, Cin], w [KH, KW, Cin, Cout]");
  for (size_t i = 0; i + 4 < wd.size(); ++i)
    if (wd[i] != 1) return ffi::Error::InvalidArgument("small_conv: batched weights");
  size_t r = xd.size(), q = wd.size();
  Shape s;
  s.h = xd[r - 3]; s.w = xd[r - 2]; s.cin = xd[r - 1];
  s.kh = wd[q - 4]; s.kw = wd[q - 3]; s.cout = wd[q - 1];
  s.ho = yd[r - 3]; s.wo = yd[r - 2];
  s.sy = stride_y; s.sx = stride_x; s.pt = pad_top; s.pl = pad_left;
  s.n = 1;
  for (size_t i = 0; i + 3 < r; ++i) {
    if (xd[i] != yd[i]) return ffi::Error::InvalidArgument("small_conv: batch dims differ");
    s.n *= xd[i];
  }
  if (wd[q - 2] != s.cin || yd[r - 1] != s.cout)
    return ffi::Error::InvalidArgument("small_conv: channel counts differ");
  if (s.cout % 8 != 0 || s.cout > 40 || s.cout < 8)
    return ffi::Error::InvalidArgument("small_conv: Cout must be 8, 16, 24, 32 or 40");
  if (s.sy < 1 || s.sx < 1) return ffi::Error::InvalidArgument("small_conv: stride < 1");
  auto work = std::make_shared<Work>();
  work->s = s;
  work->x = x.typed_data(); work->w = w.typed_data(); work->y = y->typed_data();
  work->rows = s.n * s.ho;
  int64_t threads = std::max<int64_t>(1, pool.num_threads());
  work->chunk = std::max<int64_t>(1, work->rows / (8 * threads));
  work->chunks = (work->rows + work->chunk - 1) / work->chunk;
  for (int64_t t = 1; t < std::min(threads, work->chunks); ++t)
    pool.Schedule([work] { work->drain(); });
  work->drain();
  // every chunk is claimed: wait for those other threads are still running, yielding
  // the core (on a loaded machine the thread waited for may need this one's core)
  while (work->done.load(std::memory_order_acquire) < work->chunks) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(AsymlocSmallConv, SmallConv,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("stride_y")
                                  .Attr<int64_t>("stride_x")
                                  .Attr<int64_t>("pad_top")
                                  .Attr<int64_t>("pad_left"));

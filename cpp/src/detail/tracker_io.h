// SPDX-License-Identifier: Apache-2.0
#pragma once
// The Tracker's kept steps and its checkpoint format (private to libkse): a magic and a format
// number, then every field in a fixed order, numbers in this build's byte order. One io()
// per type lists its fields once for both directions (Writer and Reader).
#include <Eigen/Core>
#include <cstdint>
#include <cstring>
#include <deque>
#include <limits>
#include <type_traits>
#include <utility>
#include <vector>

#include "detail/noise_scale.h"
#include "detail/track_filter.h"
#include "detail/track_internal.h"
#include "kse/errors.h"
#include "kse/tracker.h"

namespace kse::detail {

// One step as the Tracker keeps it until nothing needs it.
struct StepRecord {
  std::int64_t index = 0;
  double t = 0.0;
  Vec2 z = Vec2::Constant(std::numeric_limits<double>::quiet_NaN());
  bool has_fix = false;
  RowsX4 mix;    // the K rows of the fix's mixture (empty without a fix)
  RowsX4 total;  // with a per-fix error_sigma: mix plus the correlated part (else empty)
  double sigma = std::numeric_limits<double>::quiet_NaN();
  bool has_gt = false;
  Vec2 gt = Vec2::Zero();
};

inline constexpr char kTrackerMagic[8] = {'K', 'S', 'E', 'T', 'R', 'K', '\0', '\2'};

class Writer {
 public:
  std::vector<std::uint8_t> out;
  void bytes(const void* p, std::size_t n) {
    const auto* b = static_cast<const std::uint8_t*>(p);
    out.insert(out.end(), b, b + n);
  }
  void header() { bytes(kTrackerMagic, sizeof kTrackerMagic); }
  template <class T>
  void operator()(const T& v);
};

class Reader {
 public:
  Reader(const std::uint8_t* data, std::size_t size) : p_(data), n_(size) {}
  void bytes(void* d, std::size_t k) {
    KSE_CHECK(k <= n_ - pos_, "bytes: truncated Tracker checkpoint");
    if (k > 0) std::memcpy(d, p_ + pos_, k);
    pos_ += k;
  }
  void header() {
    char m[sizeof kTrackerMagic] = {};
    KSE_CHECK(n_ >= sizeof m, "bytes: not a Tracker checkpoint (too short)");
    bytes(m, sizeof m);
    KSE_CHECK(std::memcmp(m, kTrackerMagic, sizeof m) == 0,
              "bytes: not a Tracker checkpoint of this format (bad magic)");
  }
  // The most elements a container can have with the bytes left (each takes at least one).
  [[nodiscard]] std::size_t left() const { return n_ - pos_; }
  [[nodiscard]] bool done() const { return pos_ == n_; }
  template <class T>
  void operator()(T& v);

 private:
  const std::uint8_t* p_;
  std::size_t n_, pos_ = 0;
};

template <class T, std::enable_if_t<std::is_arithmetic_v<T> && !std::is_same_v<T, bool>, int> = 0>
void io(Writer& w, T& v) {
  w.bytes(&v, sizeof v);
}
template <class T, std::enable_if_t<std::is_arithmetic_v<T> && !std::is_same_v<T, bool>, int> = 0>
void io(Reader& r, T& v) {
  r.bytes(&v, sizeof v);
}
inline void io(Writer& w, bool& v) {
  const std::uint8_t b = v ? 1 : 0;
  w.bytes(&b, 1);
}
inline void io(Reader& r, bool& v) {
  std::uint8_t b = 0;
  r.bytes(&b, 1);
  KSE_CHECK(b <= 1, "bytes: not a Tracker checkpoint (a flag is " << int(b) << ")");
  v = b == 1;
}
template <class Ar, class E, std::enable_if_t<std::is_enum_v<E>, int> = 0>
void io(Ar& ar, E& e) {
  auto v = static_cast<std::int32_t>(e);
  ar(v);
  e = static_cast<E>(v);
}

template <class S, int R, int C, int O, int MR, int MC>
void io(Writer& w, Eigen::Matrix<S, R, C, O, MR, MC>& m) {
  std::int64_t rows = m.rows(), cols = m.cols();
  w(rows);
  w(cols);
  for (Eigen::Index i = 0; i < m.rows(); ++i)
    for (Eigen::Index j = 0; j < m.cols(); ++j) w(m(i, j));
}
template <class S, int R, int C, int O, int MR, int MC>
void io(Reader& r, Eigen::Matrix<S, R, C, O, MR, MC>& m) {
  std::int64_t rows = 0, cols = 0;
  r(rows);
  r(cols);
  KSE_CHECK(rows >= 0 && cols >= 0 && (R == Eigen::Dynamic || rows == R) &&
                (C == Eigen::Dynamic || cols == C) &&
                (cols == 0 || static_cast<std::uint64_t>(rows) <= r.left() / sizeof(S) / cols),
            "bytes: not a Tracker checkpoint (a matrix of " << rows << " x " << cols << ")");
  m.resize(rows, cols);
  for (Eigen::Index i = 0; i < m.rows(); ++i)
    for (Eigen::Index j = 0; j < m.cols(); ++j) r(m(i, j));
}

template <class Ar, class T, class U>
void io(Ar& ar, std::pair<T, U>& p) {
  ar(p.first);
  ar(p.second);
}

template <class Seq>
void io_seq(Writer& w, Seq& s) {
  std::int64_t n = static_cast<std::int64_t>(s.size());
  w(n);
  for (auto& x : s) w(x);
}
template <class Seq>
void io_seq(Reader& r, Seq& s) {
  std::int64_t n = 0;
  r(n);
  KSE_CHECK(n >= 0 && static_cast<std::uint64_t>(n) <= r.left(),
            "bytes: not a Tracker checkpoint (a list of " << n << ")");
  s.clear();
  s.resize(static_cast<std::size_t>(n));
  for (auto& x : s) r(x);
}
template <class Ar, class T, class A>
void io(Ar& ar, std::vector<T, A>& v) {
  io_seq(ar, v);
}
template <class Ar, class T, class A>
void io(Ar& ar, std::deque<T, A>& v) {
  io_seq(ar, v);
}
// std::vector<bool> has no references to its elements: not used here.

template <class Ar>
void io(Ar& ar, CtrvNoise& n) {
  ar(n.sigma_accel);
  ar(n.sigma_yaw_accel);
  ar(n.yaw_rate_tau);
}

template <class Ar, class T>
void io_optional(Ar& ar, std::optional<T>& o) {
  bool has = o.has_value();
  ar(has);
  if (!has) {
    o.reset();
    return;
  }
  if (!o) o.emplace();
  ar(*o);
}

template <class Ar>
void io(Ar& ar, TrackConfig& c) {
  ar(c.filter);
  ar(c.gating);
  ar(c.reject_level);
  io(ar, c.process_noise);
  ar(c.sigma_points.alpha);
  ar(c.sigma_points.beta);
  ar(c.sigma_points.kappa);
  ar(c.gsf.max_components);
  ar(c.gsf.prune_weight);
  ar(c.gsf.merge);
  io_optional(ar, c.initial_state);
  io_optional(ar, c.initial_cov);
  for (double* d :
       {&c.init_sigma_position, &c.init_sigma_heading, &c.init_sigma_speed, &c.init_sigma_yaw_rate,
        &c.init_baseline, &c.init_window, &c.max_predict_dt, &c.reinit_gap})
    ar(*d);
  ar(c.gap_cross_terms);
  ar(c.canonical_speed);
  ar(c.error_share);
  ar(c.error_tau);
  ar(c.error_max_sigma);
  ar(c.lost_rejections);
  ar(c.max_speed);
  ar(c.consistent_fixes);
  ar(c.consistent_span);
  ar(c.noise_scale_window);
  ar(c.noise_scale_min);
  ar(c.noise_scale_max);
}

template <class Ar>
void io(Ar& ar, Start& s) {
  std::int64_t index = s.index, fit_from = s.fit_from;
  ar(index);
  ar(fit_from);
  s.index = static_cast<Eigen::Index>(index);
  s.fit_from = static_cast<Eigen::Index>(fit_from);
  ar(s.state);
  ar(s.cov);
  ar(s.t_ref);
  ar(s.p);
  ar(s.vel);
  ar(s.cpp);
  ar(s.cpv);
  ar(s.cvv);
}

template <class Ar>
void io(Ar& ar, FilterCounters& c) {
  ar(c.posterior_repairs);
  ar(c.predict_recoveries);
  ar(c.numerical_resets);
}

template <class Ar>
void io(Ar& ar, TrackerCounters& c) {
  for (std::int64_t* v : {&c.n_fixes, &c.n_rejected, &c.n_reinit, &c.n_restarts,
                          &c.n_consistent_restarts, &c.n_flips, &c.merges})
    ar(*v);
  io(ar, c.filter);
}

template <class Ar>
void io(Ar& ar, FilterBank& b) {
  ar(b.weight);
  ar(b.mean);
  ar(b.factor);
}

template <class Ar>
void io(Ar& ar, StepRecord& s) {
  ar(s.index);
  ar(s.t);
  ar(s.z);
  ar(s.has_fix);
  ar(s.mix);
  ar(s.total);
  ar(s.sigma);
  ar(s.has_gt);
  ar(s.gt);
}

template <class Ar>
void io(Ar& ar, ScaleSample& q) {
  ar(q.z);
  ar(q.a);
  ar(q.mu);
  ar(q.p);
  ar(q.w);
  ar(q.r);
}

template <class Ar>
void io(Ar& ar, TrackerRow& r) {
  ar(r.index);
  ar(r.t);
  ar(r.final);
  ar(r.state);
  ar(r.cov);
  for (bool* b : {&r.has_fix, &r.rejected, &r.initialized, &r.reinit, &r.restarted,
                  &r.restarted_consistent, &r.coasted, &r.has_ground_truth})
    ar(*b);
  for (double* d : {&r.nis, &r.noise_scale, &r.gate_statistic, &r.gate_threshold, &r.error,
                    &r.level, &r.level_exact, &r.nees})
    ar(*d);
  ar(r.mixture_weights);
  ar(r.mixture_means);
  ar(r.mixture_covs);
  io(ar, r.counters);
}

template <class T>
void Writer::operator()(const T& v) {
  io(*this, const_cast<T&>(v));
}
template <class T>
void Reader::operator()(T& v) {
  io(*this, v);
}

}  // namespace kse::detail

// SPDX-License-Identifier: Apache-2.0
// kse::Tracker: run_track's runner one step at a time. The steps since a pending start search
// began are kept; the search (detail::initialise) is retried as steps arrive and decided once
// its answer cannot change with later steps (it says so: data_limited), then the kept steps are
// replayed through the same step logic as run_track had, so the rows are those of run_track.
#include "kse/tracker.h"

#include <Eigen/Cholesky>
#include <algorithm>
#include <cmath>
#include <deque>
#include <limits>
#include <typeinfo>

#include "detail/mat2.h"
#include "detail/noise_scale.h"
#include "detail/track_filter.h"
#include "detail/track_internal.h"
#include "detail/tracker_io.h"
#include "kse/errors.h"

namespace kse {

namespace {

using detail::RowsX2;
using detail::RowsX4;
using detail::Start;
using detail::StepNoise;
using detail::StepRecord;
using detail::TrackFilter;
using detail::TrackInputs;

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
// The sharpest fix the filters take (run_track's check_inputs).
constexpr double kTrackSigmaMin = 1e-6;
// chi2_2 quantile at 0.999: -2 ln(0.001).
constexpr double kLostNis = 13.815510557964274;
// The level of the consistency tests of suspect fixes (their own line fit; the fit against the
// filter): 99 %.
constexpr double kConsistentLevel = 0.99;
// A pending restart that found no fix (at the end of the drive): never.
constexpr std::int64_t kNever = std::numeric_limits<std::int64_t>::max();

// TrackConfig's restarts after a fix (BuiltinRestartPolicy): from the run of suspect fixes once
// it has consistent_fixes of them over consistent_span; a new start after lost_rejections.
RestartDecision builtin_after_fix(const TrackConfig& c, std::int64_t suspects, double run_span) {
  RestartDecision d;
  d.from_run = c.consistent_fixes > 0 && c.lost_rejections > 0 && suspects >= c.consistent_fixes &&
               run_span >= c.consistent_span;
  d.search = c.lost_rejections > 0 && suspects >= c.lost_rejections;
  return d;
}

// Whether p is absent or exactly the built-in B (a Python subclass is another type).
template <class B, class P>
bool builtin(const std::shared_ptr<P>& p) {
  return !p || typeid(*p) == typeid(B);
}

// A filter with value semantics (the Tracker's copy clones it).
struct FilterHolder {
  std::unique_ptr<TrackFilter> p;
  FilterHolder() = default;
  FilterHolder(const FilterHolder& o) : p(o.p ? o.p->clone() : nullptr) {}
  FilterHolder(FilterHolder&&) noexcept = default;
  FilterHolder& operator=(const FilterHolder& o) {
    if (this != &o) p = o.p ? o.p->clone() : nullptr;
    return *this;
  }
  FilterHolder& operator=(FilterHolder&&) noexcept = default;
  ~FilterHolder() = default;
  TrackFilter* operator->() const { return p.get(); }
  explicit operator bool() const { return p != nullptr; }
};

// The row's evaluation against the ground truth (evaluate_step, as evaluate_track's).
void set_evaluation(TrackerRow& row, const StepEvaluation& e) {
  row.error = e.error;
  row.level = e.level;
  row.level_exact = e.level_exact;
  row.nees = e.nees;
}

void set_mixture(TrackerRow& row, const Gmm2& m) {
  row.mixture_weights = m.weights();
  row.mixture_means = m.means();
  row.mixture_covs = m.covs();
}

void set_gaussian(TrackerRow& row) {
  row.mixture_weights = {1.0};
  row.mixture_means = {row.state.head<2>()};
  row.mixture_covs = {row.cov.topLeftCorner<2, 2>()};
}

// A final row of step s with nothing filtered in it yet.
TrackerRow final_row(const StepRecord& s) {
  TrackerRow row;
  row.index = s.index;
  row.t = s.t;
  row.final = true;
  row.has_fix = s.has_fix;
  row.has_ground_truth = s.has_gt;
  return row;
}

// Contiguous copies of the steps for the detail functions (TrackInputs); f(in) gets them. The
// fixes' sigmas are multiplied by scale (the online noise scale).
template <class It, class F>
auto with_inputs(It first, It last, int k, double scale, F&& f) {
  const auto n = static_cast<Eigen::Index>(std::distance(first, last));
  const int kk = std::max(k, 1);
  Eigen::VectorXd t(n);
  RowsX2 fx(n, 2);
  RowsX4 mx = RowsX4::Constant(n * kk, 4, kNaN);
  std::vector<std::uint8_t> has(static_cast<std::size_t>(n), 0);
  Eigen::Index i = 0;
  for (It it = first; it != last; ++it, ++i) {
    const StepRecord& s = *it;
    t(i) = s.t;
    fx.row(i) = s.z.transpose();
    has[static_cast<std::size_t>(i)] = s.has_fix ? 1 : 0;
    if (s.has_fix) mx.middleRows(i * kk, kk) = s.total.rows() > 0 ? s.total : s.mix;
  }
  if (scale != 1.0) mx.middleCols(1, 2) *= scale;
  const Eigen::Ref<const Eigen::VectorXd> tr(t);
  const Eigen::Ref<const RowsX2> fr(fx);
  const Eigen::Ref<const RowsX4> mr(mx);
  return f(TrackInputs{tr, fr, mr, kk, has});
}

}  // namespace

class Tracker::Impl {
 public:
  Impl(const TrackConfig& c, const TrackerOptions& o)
      : c_(c), o_(o), correlated_(c.error_share > 0.0 || o.error_sigma) {
    c_.check();
    KSE_CHECK(!o_.error_sigma || c_.error_share == 0.0,
              "error_share: must be 0 with a per-fix error_sigma (one correlated part), got "
                  << c_.error_share);
    if (o_.error_sigma) c_.sigma_points.check(7, "sigma_points");
    gate_threshold_ = detail::gate_threshold(c_);
    custom_initiator_ = !builtin<BuiltinInitiator>(o_.initiator);
  }

  TrackerRow step(double t, const std::optional<Vec2>& fix,
                  const Eigen::Ref<const MixtureRows>& mixture, double sigma,
                  const std::optional<Vec2>& gt);
  void finish();
  [[nodiscard]] TrackerRow predict(double t) const;
  [[nodiscard]] TrackerCounters counters() const {
    TrackerCounters n = n_;
    n.filter = retired_;
    n.merges = retired_merges_;
    if (filter_) {
      n.filter += filter_->counters();
      n.merges += filter_->merges();
    }
    return n;
  }
  void write(detail::Writer& w) const;
  void read(detail::Reader& r);

  TrackConfig c_;
  TrackerOptions o_;
  bool correlated_ = false;  // the filter carries the fix-error state
  double gate_threshold_ = kNaN;
  bool custom_initiator_ = false;     // an initiator other than the built-in
  int k_ = 0;                         // components per fix (from the first fix)
  std::deque<StepRecord> buf_;        // the steps still needed, by index from buf_.front().index
  std::int64_t n_in_ = 0, next_ = 0;  // steps taken; the first step not yet run through
  double t_last_ = kNaN;              // the last step's time
  bool finished_ = false;
  std::deque<TrackerRow> final_;  // final rows not yet popped
  TrackerRow last_row_;           // the final row of the last step, once out

 private:
  StepRecord record_of(double t, const std::optional<Vec2>& fix,
                       const Eigen::Ref<const MixtureRows>& mixture, double sigma,
                       const std::optional<Vec2>& gt) const;
  void check_step(double t, const std::optional<Vec2>& fix,
                  const Eigen::Ref<const MixtureRows>& mixture, double sigma,
                  const std::optional<Vec2>& gt) const;
  const StepRecord& at(std::int64_t i) const {
    return buf_[static_cast<std::size_t>(i - buf_.front().index)];
  }
  void drain(bool end);
  void trim();
  void emit(TrackerRow row) {
    if (row.index == n_in_ - 1) last_row_ = row;
    final_.push_back(std::move(row));
  }
  [[nodiscard]] TrackerRow provisional();
  void fill_noise(const StepRecord& s, double heading, StepNoise& out, bool scaled = true) const;
  void learn_scale(const StepRecord& s);
  void add_prior(const Gaussian2& g) {
    sample_.a = {1.0};
    sample_.mu = {g.mean};
    sample_.p = {g.cov};
  }
  void add_prior(const Gmm2& g) {
    sample_.a = g.weights();
    sample_.mu = g.means();
    sample_.p = g.covs();
  }
  bool error_cov_at(std::int64_t from, double heading, bool end, Mat2& out) const;
  Start search(std::int64_t from, bool end, bool& limited);
  bool find_start(std::int64_t from, bool end, bool restart, Start& out);
  bool ask_initiator(std::int64_t from, bool end, bool restart, Start& out);
  [[nodiscard]] InitiatorInput initiator_input(std::int64_t from, bool end, bool restart) const;
  void check_start(const InitiatorStart& r, std::int64_t from) const;
  bool gate(std::int64_t i, const Vec2& z);
  bool gap_restart(std::int64_t i, double dt);
  RestartDecision restart_decision(std::int64_t i, bool reject, bool suspect, double nis_dom);
  [[nodiscard]] bool worth_searching(std::int64_t from) const;
  bool try_start(bool end);
  void make_filter(const Vec5& s0, const Mat5& p0, const Mat2& b0);
  void retire_filter() {
    retired_ += filter_->counters();
    retired_merges_ += filter_->merges();
  }
  void schedule(std::int64_t from, bool lost) {
    pending_active_ = true;
    pending_decided_ = false;
    pending_from_ = from;
    pending_lost_ = lost;
    last_attempt_n_ = -1;
    search_resume_ = -1;
  }
  [[nodiscard]] bool needs_decision(std::int64_t i) const;
  bool decide(bool end);
  bool process(std::int64_t i, bool end);
  bool advance(std::int64_t i, double dt);
  void predict_filter(TrackFilter& f, double dt, const Mat2& b) const;
  void use_fix(std::int64_t i);
  void push_suspect(std::int64_t i, double t);
  bool restart_from_consistent_fixes(std::int64_t i);
  void record(std::int64_t i);
  void emit_pre_start(const TrackerRow& start_row);

  // run_track's runner state (track.cc before the Tracker, one to one).
  FilterHolder filter_;
  bool started_ = false, update_at_start_ = true;
  std::int64_t start_ = -1;
  Start first_, pending_;
  bool pending_active_ = false, pending_decided_ = false, pending_lost_ = false;
  std::int64_t pending_from_ = 0, reinit_at_ = -1;
  std::int64_t last_attempt_n_ = -1;  // n_in_ at the last undecided search (-1: none)
  std::int64_t search_resume_ = -1;   // its first anchor candidate still open (-1: none)
  int rejections_ = 0;                // consecutive suspect fixes
  // The run of suspect fixes: its length, its first fix's time and the fixes that may still
  // enter a consistency window (its last consistent_fixes and those within consistent_span).
  std::int64_t run_size_ = 0;
  double run_front_t_ = 0.0;
  std::deque<std::pair<std::int64_t, double>> run_tail_;
  Mat2 last_b_ = Mat2::Zero();
  double t_prev_ = kNaN;  // the time of the last step run through
  StepNoise noise_;
  // The online noise scale (TrackConfig::noise_scale_window): the last fixes' innovations and
  // the scale they give, in force for the next fix.
  std::deque<detail::ScaleSample> scale_win_;
  double scale_ = 1.0;
  detail::ScaleSample sample_;  // the fix being used, before its update
  TrackerCounters n_;           // counts (filter and merges: see counters())
  FilterCounters retired_;      // counters of filters replaced by a restart
  std::int64_t retired_merges_ = 0;
  TrackerRow row_;      // the row being built
  FilterHolder coast_;  // the provisional rows' filter (none once a step is run through)
  double coast_t_ = kNaN;

  friend class Tracker;
};

// ---- input -------------------------------------------------------------------------------------

void Tracker::Impl::check_step(double t, const std::optional<Vec2>& fix,
                               const Eigen::Ref<const MixtureRows>& mixture, double sigma,
                               const std::optional<Vec2>& gt) const {
  KSE_CHECK(!finished_, "t: the drive is finished (finish() was called); reset() starts a new one");
  KSE_CHECK(std::isfinite(t), "t: must be finite, got " << t);
  KSE_CHECK(n_in_ == 0 || t > t_last_,
            "t: must be strictly increasing (dt > 0), got " << t << " after " << t_last_);
  KSE_CHECK(o_.error_sigma || std::isnan(sigma),
            "error_sigma: given, but the Tracker was made without TrackerOptions::error_sigma");
  if (gt) KSE_CHECK(gt->allFinite(), "ground_truth: must be finite");
  if (!fix) return;
  const bool nx = std::isnan((*fix)(0)), ny = std::isnan((*fix)(1));
  KSE_CHECK(nx == ny, "fix: both coordinates must be NaN (no fix) or finite");
  if (nx) return;
  KSE_CHECK(fix->allFinite(), "fix: must be finite or NaN, got inf");
  const int k = static_cast<int>(mixture.rows());
  KSE_CHECK(k_ == 0 || k == k_,
            "mixture: must have K = " << k_ << " rows (as the first fix), got " << k);
  detail::check_mixture_rows(
      k, [&](int j) { return mixture.row(j).data(); }, "mixture", -1);
  for (int j = 0; j < k; ++j) {
    KSE_CHECK(mixture(j, 1) >= kTrackSigmaMin && mixture(j, 2) >= kTrackSigmaMin,
              "mixture: sigma_x and sigma_y must be >= "
                  << kTrackSigmaMin << " m for the filters, got component " << j << " ("
                  << mixture(j, 1) << ", " << mixture(j, 2) << ")");
  }
  KSE_CHECK(!o_.error_sigma || (std::isfinite(sigma) && sigma >= kTrackSigmaMin),
            "error_sigma: must be finite and >= " << kTrackSigmaMin
                                                  << " m where there is a fix, got " << sigma);
}

// The step as kept: with a per-fix error_sigma also its total noise, the mixture plus the
// correlated part (cov + min(sigma, max_sigma)^2 I), which a start from the fixes reads.
StepRecord Tracker::Impl::record_of(double t, const std::optional<Vec2>& fix,
                                    const Eigen::Ref<const MixtureRows>& mixture, double sigma,
                                    const std::optional<Vec2>& gt) const {
  StepRecord s;
  s.index = n_in_;
  s.t = t;
  s.has_fix = fix && !std::isnan((*fix)(0));
  if (s.has_fix) {
    s.z = *fix;
    s.mix = mixture;
  }
  if (s.has_fix && o_.error_sigma) {
    s.sigma = sigma;
    s.total = s.mix;
    const double e = std::min(sigma, c_.error_max_sigma);
    for (Eigen::Index k = 0; k < s.total.rows(); ++k) {
      auto row = s.total.row(k);
      const double vx = row(1) * row(1) + e * e, vy = row(2) * row(2) + e * e;
      const double cxy = row(3) * row(1) * row(2);
      row(1) = std::sqrt(vx);
      row(2) = std::sqrt(vy);
      row(3) = cxy / (row(1) * row(2));
    }
  }
  s.has_gt = gt.has_value();
  if (gt) s.gt = *gt;
  return s;
}

TrackerRow Tracker::Impl::step(double t, const std::optional<Vec2>& fix,
                               const Eigen::Ref<const MixtureRows>& mixture, double sigma,
                               const std::optional<Vec2>& gt) {
  check_step(t, fix, mixture, sigma, gt);
  StepRecord s = record_of(t, fix, mixture, sigma, gt);
  if (s.has_fix && k_ == 0) k_ = static_cast<int>(mixture.rows());
  buf_.push_back(std::move(s));
  ++n_in_;
  t_last_ = t;
  drain(false);
  trim();
  return next_ == n_in_ && started_ ? last_row_ : provisional();
}

void Tracker::Impl::finish() {
  drain(true);
  if (!started_) {  // no fix at all: nothing to start from
    for (const StepRecord& s : buf_) {
      TrackerRow row = final_row(s);
      row.counters = counters();
      emit(row);
    }
    next_ = n_in_;
  }
  trim();
  finished_ = true;
}

// Drops the steps nothing needs any more: those run through, except the suspect fixes that may
// enter a consistency window and the steps of an undecided restart search.
void Tracker::Impl::trim() {
  std::int64_t keep = started_ ? next_ : 0;
  if (!run_tail_.empty()) keep = std::min(keep, run_tail_.front().first);
  if (pending_active_ && !pending_decided_) keep = std::min(keep, pending_from_);
  while (!buf_.empty() && buf_.front().index < keep) buf_.pop_front();
}

// The current step's row while it is not final: the filter's last final state coasted to the
// step (kept from step to step, so that each step predicts over its own dt only).
TrackerRow Tracker::Impl::provisional() {
  TrackerRow row;
  if (filter_ && o_.provisional) {
    if (!coast_) {
      coast_ = filter_;
      coast_t_ = t_prev_;
    }
    if (t_last_ > coast_t_) predict_filter(*coast_.p, t_last_ - coast_t_, last_b_);
    coast_t_ = t_last_;
    coast_->vehicle_moments(row.state, row.cov);
    row.initialized = true;
    row.coasted = pending_active_;
    if (o_.position_mixture) set_mixture(row, coast_->position_mixture());
  }
  const StepRecord& s = buf_.back();
  row.index = s.index;
  row.t = s.t;
  row.final = false;
  row.has_fix = s.has_fix;
  row.has_ground_truth = s.has_gt;
  row.counters = counters();
  return row;
}

// ---- the start searches ------------------------------------------------------------------------

// Step s's noise in the inertial frame of `heading`: the white part (the mixture, less the
// error_share) and the correlated part (error_share of the dominant component, or the per-fix
// error_sigma^2 I), bounded by error_max_sigma.
// scaled: every covariance times the online noise scale squared.
void Tracker::Impl::fill_noise(const StepRecord& s, double heading, StepNoise& out,
                               bool scaled) const {
  const Eigen::Ref<const RowsX4> m(s.mix);
  if (!o_.error_sigma) {
    detail::fill_noise(m, 0, k_, heading, c_.error_share, c_.error_max_sigma, out);
  } else {
    detail::fill_noise(m, 0, k_, heading, 0.0, out);
    const double e = std::min(s.sigma, c_.error_max_sigma);
    out.correlated = e * e * Mat2::Identity();
  }
  if (!scaled || scale_ == 1.0) return;
  const double s2 = scale_ * scale_;
  for (Mat2& r : out.cov_inertial) r *= s2;
  out.condensed *= s2;
  out.correlated *= s2;
  out.dominant *= s2;
}

// The fix of step s into the noise-scale window (its innovation against the prediction it was
// offered to, sample_), and the scale for the next fix (detail/noise_scale.h).
void Tracker::Impl::learn_scale(const StepRecord& s) {
  if (c_.noise_scale_window <= 0) return;
  sample_.z = s.z;
  scale_win_.push_back(sample_);
  while (static_cast<int>(scale_win_.size()) > c_.noise_scale_window) scale_win_.pop_front();
  scale_ = detail::estimate_noise_scale(scale_win_, c_.noise_scale_min, c_.noise_scale_max);
}

// The correlated part's covariance of the first fix at or after `from`, rotated with heading;
// false while there is none yet (before the end of the drive).
bool Tracker::Impl::error_cov_at(std::int64_t from, double heading, bool end, Mat2& out) const {
  out = Mat2::Zero();
  if (!correlated_) return true;
  for (const StepRecord& s : buf_) {
    if (s.index < from || !s.has_fix) continue;
    StepNoise nz;
    fill_noise(s, heading, nz);
    out = nz.correlated;
    return true;
  }
  if (!end) return false;
  out = (o_.error_sigma ? 1.0 : c_.error_share) * Mat2::Identity();
  return true;
}

// detail::initialise over the kept steps from `from`, in step indices; limited: the answer may
// still change with later steps. Before the end of the drive a retry goes on at the anchor
// candidate where the last one stopped (search_resume_) and stops at the first limited one.
Start Tracker::Impl::search(std::int64_t from, bool end, bool& limited) {
  auto first =
      buf_.begin() + static_cast<std::ptrdiff_t>(std::clamp<std::int64_t>(
                         from - buf_.front().index, 0, static_cast<std::int64_t>(buf_.size())));
  detail::SearchResume resume{std::max<std::int64_t>(search_resume_ - from, 0), !end};
  Start s = with_inputs(first, buf_.end(), k_, scale_, [&](const TrackInputs& in) {
    return detail::initialise(in, 0, c_, &limited, &resume);
  });
  search_resume_ = limited ? from + resume.candidate : -1;
  if (s.index >= 0) s.index += from;
  if (s.fit_from >= 0) s.fit_from += from;
  return s;
}

// Whether a search that was undecided before the last step may be decided now: only a fix, or
// a step more than init_window after the search's first fix, can end one of its scans (a scan
// runs over fixes and ends at its window; the anchors lie within init_window of the first fix).
bool Tracker::Impl::worth_searching(std::int64_t from) const {
  if (last_attempt_n_ != n_in_ - 1) return true;
  const StepRecord& last = buf_.back();
  if (last.has_fix) return true;
  for (const StepRecord& s : buf_) {
    if (s.index >= from && s.has_fix) return last.t - s.t > c_.init_window;
  }
  return false;
}

bool Tracker::Impl::try_start(bool end) {
  if (buf_.empty()) return false;
  Vec5 s0;
  Mat5 p0;
  Mat2 b0 = Mat2::Zero();
  if (c_.initial_state) {
    s0 = *c_.initial_state;
    p0 = c_.initial_cov ? *c_.initial_cov : detail::default_cov(c_);
    if (!error_cov_at(0, s0(2), end, b0)) return false;
    start_ = 0;
  } else {
    Start s;
    if (!find_start(0, end, false, s)) return false;
    if (s.index < 0) return false;  // no fix at all (the end of the drive)
    first_ = s;
    start_ = s.index;
    update_at_start_ = false;
    s0 = first_.state;
    p0 = first_.cov;
    error_cov_at(start_, s0(2), end, b0);
  }
  KSE_CHECK((p0 - p0.transpose()).cwiseAbs().maxCoeff() <= 1e-9 * p0.cwiseAbs().maxCoeff(),
            "initial_cov: must be symmetric");
  make_filter(s0, p0, b0);
  started_ = true;
  next_ = start_;
  last_attempt_n_ = -1;
  return true;
}

void Tracker::Impl::make_filter(const Vec5& s0, const Mat5& p0, const Mat2& b0) {
  last_b_ = b0;
  try {
    filter_.p = detail::make_track_filter(c_, s0, p0, last_b_, correlated_);
  } catch (const InvalidArgument& e) {
    throw InvalidArgument(std::string(c_.initial_state ? "initial_cov/config: " : "") + e.what());
  }
  if (c_.canonical_speed && filter_->canonicalize()) ++n_.n_flips;
  rejections_ = 0;
  run_size_ = 0;
  run_tail_.clear();
}

// A pending restart needs its decision from the first fix of its search on (it starts at a fix,
// and its bridge begins at one); the steps before that coast whatever it decides.
bool Tracker::Impl::needs_decision(std::int64_t i) const {
  for (const StepRecord& s : buf_) {
    if (s.index > i) break;
    if (s.index >= pending_from_ && s.has_fix) return true;
  }
  return false;
}

bool Tracker::Impl::decide(bool end) {
  Start s;
  if (!find_start(pending_from_, end, true, s)) return false;
  pending_ = s;
  reinit_at_ = s.index >= 0 ? s.index : kNever;  // none: coast to the end
  pending_decided_ = true;
  last_attempt_n_ = -1;
  return true;
}

// ---- the components (kse/track_components.h) ---------------------------------------------------

// A start from the steps at and after `from` (the initiator; absent: the built-in search);
// false while it is undecided (before the end of the drive). out.index < 0: no start.
bool Tracker::Impl::find_start(std::int64_t from, bool end, bool restart, Start& out) {
  if (custom_initiator_) return ask_initiator(from, end, restart, out);
  if (!end && !worth_searching(from)) return false;
  bool limited = false;
  out = search(from, end, limited);
  if (limited && !end) {
    last_attempt_n_ = n_in_;
    return false;
  }
  return true;
}

bool Tracker::Impl::ask_initiator(std::int64_t from, bool end, bool restart, Start& out) {
  const std::optional<InitiatorStart> r = o_.initiator->start(initiator_input(from, end, restart));
  out = Start{};
  if (!r) return end;
  check_start(*r, from);
  out.index = static_cast<Eigen::Index>(r->index);
  out.state = r->state;
  out.cov = r->cov;
  return true;
}

InitiatorInput Tracker::Impl::initiator_input(std::int64_t from, bool end, bool restart) const {
  InitiatorInput in;
  in.config = c_;
  in.first_index = std::max(from, buf_.front().index);
  in.end = end;
  in.restart = restart;
  const auto first =
      buf_.begin() + static_cast<std::ptrdiff_t>(in.first_index - buf_.front().index);
  with_inputs(first, buf_.end(), k_, scale_, [&](const TrackInputs& ti) {
    in.t = ti.t;
    in.fixes = ti.fixes;
    in.mixtures = ti.mix;
    in.k = ti.k_count;
    in.has_fix = ti.has_fix;
    return 0;
  });
  return in;
}

void Tracker::Impl::check_start(const InitiatorStart& r, std::int64_t from) const {
  KSE_CHECK(r.index >= from && r.index < n_in_ && at(r.index).has_fix,
            "initiator: the start's index must be a step with a fix in ["
                << from << ", " << n_in_ - 1 << "], got " << r.index);
  KSE_CHECK(r.state.allFinite(),
            "initiator: the start's state must be finite, got " << r.state.transpose());
  const bool symmetric =
      (r.cov - r.cov.transpose()).cwiseAbs().maxCoeff() <= 1e-9 * r.cov.cwiseAbs().maxCoeff();
  KSE_CHECK(r.cov.allFinite() && symmetric && r.cov.llt().info() == Eigen::Success,
            "initiator: the start's cov must be finite, symmetric and positive definite");
}

// The gate's decision on the fix z of step i (row_.nis and noise_ are the step's); the row gets
// its statistic and threshold.
bool Tracker::Impl::gate(std::int64_t i, const Vec2& z) {
  const Vec2 nu = z - filter_->measurement_mean();
  if (!o_.gate) {
    const bool r = detail::gate_rejects(c_, row_.nis, nu, noise_, *filter_.p, &row_.gate_statistic);
    row_.gate_threshold = gate_threshold_;
    return r;
  }
  const GateInput in{c_,
                     i,
                     at(i).t,
                     z,
                     nu,
                     row_.nis,
                     filter_->measurement_prior(),
                     Gmm2(noise_.w, noise_.cov_inertial)};
  const GateDecision d = o_.gate->check(in);
  row_.gate_statistic = d.statistic;
  row_.gate_threshold = d.threshold;
  return d.reject;
}

bool Tracker::Impl::gap_restart(std::int64_t i, double dt) {
  if (!o_.restart) return dt > c_.reinit_gap;
  return o_.restart->after_gap(GapInput{c_, i, at(i).t, dt});
}

RestartDecision Tracker::Impl::restart_decision(std::int64_t i, bool reject, bool suspect,
                                                double nis_dom) {
  const double t = at(i).t;
  const double span = run_size_ > 0 ? t - run_front_t_ : 0.0;
  if (!o_.restart) return builtin_after_fix(c_, run_size_, span);
  RestartInput in;
  in.config = c_;
  in.index = i;
  in.t = t;
  in.rejected = reject;
  in.suspect = suspect;
  in.nis = row_.nis;
  in.nis_dominant = nis_dom;
  in.suspects = run_size_;
  in.run_span = span;
  in.counters = counters();
  return o_.restart->after_fix(in);
}

// ---- the steps (run_track's loop body) ---------------------------------------------------------

void Tracker::Impl::drain(bool end) {
  for (;;) {
    if (!started_) {
      if (!try_start(end)) return;
      continue;
    }
    if (next_ >= n_in_ || !process(next_, end)) return;
    ++next_;
  }
}

// Runs step i through the filter; false when it must wait for a pending start's decision.
bool Tracker::Impl::process(std::int64_t i, bool end) {
  const StepRecord& s = at(i);
  bool init_step = i == start_ && !update_at_start_;
  row_ = final_row(s);
  if (i != start_) {
    const double dt = s.t - t_prev_;
    if (!pending_active_ && gap_restart(i, dt)) schedule(i, false);
    if (pending_active_ && !pending_decided_ && needs_decision(i) && !decide(end)) return false;
    init_step = advance(i, dt);
  }
  row_.noise_scale = scale_;
  if (pending_active_) row_.coasted = true;
  if (s.has_fix && !init_step && !pending_active_) use_fix(i);
  record(i);
  t_prev_ = s.t;
  coast_.p.reset();
  return true;
}

// Moves the filter to step i: a pending restart, or the prediction over dt. Returns whether the
// filter (re)started here (then the fix at i is already in its state).
bool Tracker::Impl::advance(std::int64_t i, double dt) {
  if (pending_active_ && pending_decided_ && i == reinit_at_) {
    retire_filter();
    Mat2 b0;
    error_cov_at(i, pending_.state(2), true, b0);
    make_filter(pending_.state, pending_.cov, b0);
    (pending_lost_ ? row_.restarted : row_.reinit) = true;
    ++(pending_lost_ ? n_.n_restarts : n_.n_reinit);
    pending_active_ = false;
    reinit_at_ = -1;
    return true;
  }
  // The fix error's covariance at step i (the fix's dominant component, rotated with the
  // heading before the prediction), or the last one where there is no fix.
  const StepRecord& s = at(i);
  if (correlated_ && s.has_fix) {
    fill_noise(s, filter_->heading(), noise_);
    last_b_ = noise_.correlated;
  }
  predict_filter(*filter_.p, dt, last_b_);
  return false;
}

// Equal sub-steps of at most max_predict_dt (at most 100000 per interval; a relative 1e-9
// slack: dt = 0.1 from rounded time stamps is one step of 0.1); m sub-steps of correlation
// exp(-h / tau) with one covariance are exactly one step of exp(-dt / tau).
void Tracker::Impl::predict_filter(TrackFilter& f, double dt, const Mat2& b) const {
  const double steps = std::min(1e5, std::ceil(dt / c_.max_predict_dt * (1.0 - 1e-9)));
  const int m = std::max(1, static_cast<int>(steps));
  const double h = dt / m;
  const double phi = std::exp(-h / c_.error_tau);
  const bool cross = c_.gap_cross_terms && m > 1;
  if (cross) f.prepare_cross_terms(dt, c_.process_noise.yaw_rate_tau);
  for (int q = 0; q < m; ++q) f.predict(h, c_.process_noise, phi, b);
  if (cross) f.apply_cross_terms();
}

void Tracker::Impl::use_fix(std::int64_t i) {
  const StepRecord& s = at(i);
  ++n_.n_fixes;
  const Vec2 z = s.z;
  fill_noise(s, filter_->heading(), noise_, false);
  if (c_.noise_scale_window > 0) {  // the innovation's sample, before the noise is scaled
    sample_ = detail::ScaleSample{};
    sample_.w = noise_.w;
    sample_.r = noise_.cov_inertial;
    std::visit([this](const auto& pred) { add_prior(pred); }, filter_->measurement_prior());
    fill_noise(s, filter_->heading(), noise_);
  }
  // NIS under the step's noise, and under its dominant component alone (lost track below).
  double nis_dom = 0.0;
  filter_->nis(z, noise_.condensed, (1.0 - c_.error_share) * noise_.dominant, row_.nis, nis_dom);
  bool reject = gate(i, z);
  if (!reject) {  // the speed gate: an update that implies more than max_speed is undone
    const bool bounded = std::isfinite(c_.max_speed);
    if (bounded) filter_->save();
    filter_->update(z, noise_);
    reject = bounded && !(std::abs(filter_->speed()) <= c_.max_speed);
    if (reject) filter_->restore();
  }
  // Lost track: lost_rejections fixes in a row rejected, or far outside the prediction under
  // their dominant component alone (NIS above its 99.9 % quantile).
  const bool suspect = reject || !(nis_dom <= kLostNis);
  rejections_ = suspect ? rejections_ + 1 : 0;
  if (suspect) {
    push_suspect(i, s.t);
  } else {
    run_size_ = 0;
    run_tail_.clear();
  }
  if (reject) {
    row_.rejected = true;
    ++n_.n_rejected;
  } else if (c_.canonical_speed && filter_->canonicalize()) {
    ++n_.n_flips;
  }
  learn_scale(s);
  const RestartDecision d = restart_decision(i, reject, suspect, nis_dom);
  if (d.from_run && restart_from_consistent_fixes(i)) return;
  if (d.search) schedule(i + 1, true);
}

// Appends a suspect fix to the run and forgets those that can no longer enter a window (beyond
// the last consistent_fixes and more than consistent_span before this one).
void Tracker::Impl::push_suspect(std::int64_t i, double t) {
  if (run_size_ == 0) run_front_t_ = t;
  ++run_size_;
  const int k = c_.consistent_fixes;
  if (k <= 0 || c_.lost_rejections <= 0) return;  // no consistency restarts: no window
  run_tail_.emplace_back(i, t);
  while (static_cast<int>(run_tail_.size()) > k &&
         t - run_tail_.front().second > c_.consistent_span)
    run_tail_.pop_front();
}

// Consistent suspect fixes win (TrackConfig::consistent_fixes; the restart policy asked for it:
// the built-in does on a run of at least consistent_fixes suspects spanning at least
// consistent_span): a run of at least consistent_fixes suspects whose fixes of the last
// consistent_span seconds (at least the last consistent_fixes) lie on one constant-velocity line
// within their own noise, and that line's position outside the filter's 99 % region: the filter
// restarts at i from the line. Returns whether it restarted.
bool Tracker::Impl::restart_from_consistent_fixes(std::int64_t i) {
  const int k = c_.consistent_fixes;
  if (k <= 0 || c_.lost_rejections <= 0 || run_size_ < k) return false;
  const double ti = at(i).t;
  std::size_t first = run_tail_.size() - static_cast<std::size_t>(k);
  while (first > 0 && ti - run_tail_[first - 1].second <= c_.consistent_span) --first;
  std::vector<StepRecord> win;
  for (std::size_t q = first; q < run_tail_.size(); ++q) win.push_back(at(run_tail_[q].first));
  std::vector<Eigen::Index> idx(win.size());
  for (std::size_t q = 0; q < idx.size(); ++q) idx[q] = static_cast<Eigen::Index>(q);
  const detail::RunFit f =
      with_inputs(win.begin(), win.end(), k_, scale_,
                  [&](const TrackInputs& in) { return detail::fit_run(in, idx, c_); });
  if (!(f.chi2 <= chi2_quantile(kConsistentLevel, f.dof))) return false;
  if (!(f.start.state(3) <= c_.max_speed) || !f.start.cov.allFinite()) return false;
  double d2 = 0.0, unused = 0.0;
  filter_->nis(f.p, f.cpp, f.cpp, d2, unused);
  if (!(d2 > chi2_quantile(kConsistentLevel, 2))) return false;
  retire_filter();
  Mat2 b0;
  error_cov_at(i, f.start.state(2), true, b0);
  make_filter(f.start.state, f.start.cov, b0);
  row_.restarted = row_.restarted_consistent = true;
  ++n_.n_restarts;
  ++n_.n_consistent_restarts;
  return true;
}

void Tracker::Impl::record(std::int64_t i) {
  const StepRecord& s = at(i);
  row_.initialized = true;
  const bool bridged =
      pending_active_ && pending_decided_ && pending_.fit_from >= 0 && i >= pending_.fit_from;
  if (bridged) {
    pending_.bridge(s.t, row_.state, row_.cov);
  } else {
    filter_->vehicle_moments(row_.state, row_.cov);
  }
  if (s.has_gt || o_.position_distribution) {
    const Vec2 est = row_.state.head<2>();
    const Mat2 pc = row_.cov.topLeftCorner<2, 2>();
    PositionDistribution d;
    if (bridged) {
      d.gaussian = Gaussian2{est, pc};
    } else {
      d = filter_->position_distribution();
      if (d.mixture) d.gaussian = Gaussian2{est, pc};
    }
    if (s.has_gt) set_evaluation(row_, evaluate_step(s.gt, est, pc, d));
    if (o_.position_distribution) row_.position = std::move(d);
  }
  if (o_.position_mixture) {
    if (bridged) {
      set_gaussian(row_);
    } else {
      set_mixture(row_, filter_->position_mixture());
    }
  }
  row_.counters = counters();
  if (i == start_ && !update_at_start_) emit_pre_start(row_);
  emit(row_);
}

// The steps before the first start: the start's line fit where it covers them, else the state
// at the start (not initialised).
void Tracker::Impl::emit_pre_start(const TrackerRow& start_row) {
  for (const StepRecord& s : buf_) {
    if (s.index >= start_) break;
    TrackerRow row = final_row(s);
    if (first_.fit_from >= 0 && s.index >= first_.fit_from) {
      first_.bridge(s.t, row.state, row.cov);
    } else {
      row.state = start_row.state;
      row.cov = start_row.cov;
    }
    if (o_.position_mixture) set_gaussian(row);
    row.counters = start_row.counters;
    emit(row);
  }
}

TrackerRow Tracker::Impl::predict(double t) const {
  KSE_CHECK(std::isfinite(t), "t: must be finite, got " << t);
  KSE_CHECK(n_in_ == 0 || t >= t_last_,
            "t: must not be before the last step, got " << t << " before " << t_last_);
  TrackerRow row;
  row.index = n_in_;
  row.t = t;
  row.counters = counters();
  if (!filter_) return row;
  const std::unique_ptr<TrackFilter> f = filter_->clone();
  if (t > t_prev_) predict_filter(*f, t - t_prev_, last_b_);
  f->vehicle_moments(row.state, row.cov);
  row.initialized = true;
  row.coasted = pending_active_;
  if (o_.position_mixture) set_mixture(row, f->position_mixture());
  return row;
}

// ---- checkpoints -------------------------------------------------------------------------------

void Tracker::Impl::write(detail::Writer& w) const {
  w(c_);
  w(o_.error_sigma);
  w(o_.position_mixture);
  w(o_.provisional);
  w(k_);
  w(n_in_);
  w(next_);
  w(t_last_);
  w(finished_);
  w(buf_);
  w(final_);
  w(last_row_);
  w(started_);
  w(update_at_start_);
  w(start_);
  w(first_);
  w(pending_);
  w(pending_active_);
  w(pending_decided_);
  w(pending_lost_);
  w(pending_from_);
  w(reinit_at_);
  w(last_attempt_n_);
  w(search_resume_);
  w(rejections_);
  w(run_size_);
  w(run_front_t_);
  w(run_tail_);
  w(scale_win_);
  w(scale_);
  w(last_b_);
  w(t_prev_);
  w(counters());  // the filter's own counters fold into the retired ones (read())
  const bool has = static_cast<bool>(filter_);
  w(has);
  if (has) w(filter_->bank());
}

void Tracker::Impl::read(detail::Reader& r) {
  r(k_);
  r(n_in_);
  r(next_);
  r(t_last_);
  r(finished_);
  r(buf_);
  r(final_);
  r(last_row_);
  r(started_);
  r(update_at_start_);
  r(start_);
  detail::io(r, first_);
  detail::io(r, pending_);
  r(pending_active_);
  r(pending_decided_);
  r(pending_lost_);
  r(pending_from_);
  r(reinit_at_);
  r(last_attempt_n_);
  r(search_resume_);
  r(rejections_);
  r(run_size_);
  r(run_front_t_);
  r(run_tail_);
  r(scale_win_);
  r(scale_);
  r(last_b_);
  r(t_prev_);
  detail::io(r, n_);
  retired_ = n_.filter;
  retired_merges_ = n_.merges;
  bool has = false;
  r(has);
  if (has) {
    detail::FilterBank b;
    detail::io(r, b);
    filter_.p = detail::make_track_filter(c_, b, correlated_);
  }
  KSE_CHECK(r.done(), "bytes: trailing data after the checkpoint");
  KSE_CHECK(k_ >= 0 && next_ >= 0 && next_ <= n_in_ && started_ == static_cast<bool>(filter_),
            "bytes: not a consistent Tracker checkpoint");
}

// ---- Tracker -----------------------------------------------------------------------------------

Tracker::Tracker(const TrackConfig& config, const TrackerOptions& options)
    : impl_(std::make_unique<Impl>(config, options)) {}
Tracker::Tracker(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
Tracker::Tracker(const Tracker& other) : impl_(std::make_unique<Impl>(*other.impl_)) {}
Tracker::Tracker(Tracker&& other) noexcept = default;
Tracker& Tracker::operator=(const Tracker& other) {
  if (this != &other) impl_ = std::make_unique<Impl>(*other.impl_);
  return *this;
}
Tracker& Tracker::operator=(Tracker&& other) noexcept = default;
Tracker::~Tracker() = default;

TrackerRow Tracker::step(double t, const std::optional<Vec2>& fix,
                         const Eigen::Ref<const MixtureRows>& mixture, double error_sigma,
                         const std::optional<Vec2>& ground_truth) {
  return impl_->step(t, fix, mixture, error_sigma, ground_truth);
}

bool Tracker::pop_final(TrackerRow& row) {
  if (impl_->final_.empty()) return false;
  row = std::move(impl_->final_.front());
  impl_->final_.pop_front();
  return true;
}

std::vector<TrackerRow> Tracker::take_final() {
  std::vector<TrackerRow> out(std::make_move_iterator(impl_->final_.begin()),
                              std::make_move_iterator(impl_->final_.end()));
  impl_->final_.clear();
  return out;
}

void Tracker::finish() { impl_->finish(); }
TrackerRow Tracker::predict(double t) const { return impl_->predict(t); }
void Tracker::reset() { impl_ = std::make_unique<Impl>(impl_->c_, impl_->o_); }
const TrackConfig& Tracker::config() const { return impl_->c_; }
const TrackerOptions& Tracker::options() const { return impl_->o_; }
TrackerCounters Tracker::counters() const { return impl_->counters(); }
std::int64_t Tracker::steps() const { return impl_->n_in_; }
std::int64_t Tracker::pending_steps() const { return impl_->n_in_ - impl_->next_; }
std::int64_t Tracker::start_index() const { return impl_->started_ ? impl_->start_ : -1; }
bool Tracker::finished() const { return impl_->finished_; }

std::vector<std::uint8_t> Tracker::to_bytes() const {
  const TrackerOptions& o = impl_->o_;
  KSE_CHECK(builtin<BuiltinGate>(o.gate),
            "to_bytes: a Tracker with a custom gate cannot be checkpointed");
  KSE_CHECK(builtin<BuiltinInitiator>(o.initiator),
            "to_bytes: a Tracker with a custom initiator cannot be checkpointed");
  KSE_CHECK(builtin<BuiltinRestartPolicy>(o.restart),
            "to_bytes: a Tracker with a custom restart policy cannot be checkpointed");
  KSE_CHECK(!o.position_distribution,
            "to_bytes: a Tracker with position_distribution cannot be checkpointed");
  detail::Writer w;
  w.header();
  impl_->write(w);
  return std::move(w.out);
}

Tracker Tracker::from_bytes(const std::uint8_t* data, std::size_t size) {
  detail::Reader r(data, size);
  r.header();
  TrackConfig c;
  detail::io(r, c);
  TrackerOptions o;
  r(o.error_sigma);
  r(o.position_mixture);
  r(o.provisional);
  auto impl = std::make_unique<Impl>(c, o);
  impl->read(r);
  return Tracker(std::move(impl));
}

Tracker Tracker::from_bytes(const std::vector<std::uint8_t>& bytes) {
  return from_bytes(bytes.data(), bytes.size());
}

bool BuiltinRestartPolicy::after_gap(const GapInput& in) { return in.dt > in.config.reinit_gap; }

RestartDecision BuiltinRestartPolicy::after_fix(const RestartInput& in) {
  return builtin_after_fix(in.config, in.suspects, in.run_span);
}

}  // namespace kse

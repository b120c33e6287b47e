// SPDX-License-Identifier: Apache-2.0
#pragma once
/// The swappable parts of kse::Tracker (kse/tracker.h): the gate that decides whether a fix is
/// rejected, the initiator that decides where and from which state the filter (re)starts from
/// the fixes, and the restart policy that decides when the filter restarts. A Tracker takes them
/// in TrackerOptions (std::shared_ptr, shared by the Tracker's copies); an absent one is the
/// built-in, today's behaviour of TrackConfig. The Builtin* classes below are those built-ins
/// as objects (a Tracker given them gives the rows of a Tracker given none, bit for bit). Units:
/// metres, seconds, radians; positions in the inertial frame (docs/filters.md, "Components").

#include <Eigen/Core>
#include <cstdint>
#include <limits>
#include <optional>
#include <variant>
#include <vector>

#include "kse/gmm.h"
#include "kse/track.h"

namespace kse {

/// The cumulative counters of a Tracker (TrackResult's, as of a step).
struct TrackerCounters {
  std::int64_t n_fixes = 0;  ///< fixes offered to the filter (after its start)
  std::int64_t n_rejected = 0;
  std::int64_t n_reinit = 0;    ///< restarts after a gap longer than reinit_gap
  std::int64_t n_restarts = 0;  ///< lost-track restarts, every cause
  std::int64_t n_consistent_restarts = 0;
  std::int64_t n_flips = 0;  ///< canonical (v, theta) flips
  std::int64_t merges = 0;   ///< GSF reduction merges
  FilterCounters filter;     ///< repairs of every filter so far
};

/// What the Tracker knows of a fix when it asks the gate (after the prediction to its step).
struct GateInput {
  TrackConfig config;  ///< the Tracker's configuration
  std::int64_t index = 0;
  double t = 0.0;
  Vec2 fix = Vec2::Zero();
  Vec2 innovation = Vec2::Zero();  ///< nu = fix minus the predicted measurement's centre
  /// NIS of the fix under the condensed prediction plus the condensed noise (eq. 12).
  double nis = 0.0;
  /// The predicted measurement: one Gaussian (SPF) or the bank's mixture (GSF).
  std::variant<Gaussian2, Gmm2> predicted;
  /// The fix's noise mixture in the inertial frame, zero-mean (its white part: without the
  /// correlated part of error_share / error_sigma), times the online noise scale squared.
  Gmm2 noise;
};

/// The gate's answer; statistic and threshold go to TrackerRow (NaN: none).
struct GateDecision {
  bool reject = false;
  double statistic = std::numeric_limits<double>::quiet_NaN();
  double threshold = std::numeric_limits<double>::quiet_NaN();
};

/// Decides whether a fix is rejected. The speed bound (TrackConfig::max_speed) still undoes an
/// accepted update that implies more than max_speed.
class Gate {
 public:
  virtual ~Gate() = default;
  virtual GateDecision check(const GateInput& in) = 0;
};

/// The gate TrackConfig::gating / reject_level of in.config names (none, chi2, gm, mixture_chi2).
class BuiltinGate : public Gate {
 public:
  GateDecision check(const GateInput& in) override;
};

/// The steps a pending start may use: every step from the start search's first one (the first
/// step of the drive, or the step after the cause of a restart) to the last step taken.
struct InitiatorInput {
  using MixtureRows = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;
  TrackConfig config;
  std::int64_t first_index = 0;                                     ///< the step index of row 0
  Eigen::VectorXd t;                                                ///< (n,) step times
  Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor> fixes;  ///< (n, 2); NaN: no fix
  std::vector<std::uint8_t> has_fix;                                ///< (n,)
  int k = 1;                                                        ///< components per fix
  /// (n k, 4) car-frame rows (w, sigma_x, sigma_y, rho), k per step (NaN without a fix); with a
  /// per-fix error_sigma the correlated part is added, and sigmas are times the noise scale.
  MixtureRows mixtures;
  bool end = false;      ///< the end of the drive: no step will follow
  bool restart = false;  ///< a restart (after a gap or a lost track), not the first start
};

/// A start: the filter starts at step `index` (a step with a fix, at or after the input's
/// first_index; that fix counts as used) from N(state, cov), state [x, y, theta, v, theta_dot].
struct InitiatorStart {
  std::int64_t index = 0;
  Vec5 state = Vec5::Zero();
  Mat5 cov = Mat5::Identity();
};

/// Decides a start from the fixes: nullopt = not yet (before the end of the drive the Tracker
/// asks again at later steps; at its end, no start). Not asked with TrackConfig::initial_state
/// (the first start) and not for the restart from consistent suspect fixes (the restart policy).
class Initiator {
 public:
  virtual ~Initiator() = default;
  virtual std::optional<InitiatorStart> start(const InitiatorInput& in) = 0;
};

/// The robust start of TrackConfig (init_window, init_baseline, ...; docs/filters.md). Given
/// this object, the Tracker runs its own incremental search (and reports the line fit over the
/// steps before the start); start() runs the same search on the input.
class BuiltinInitiator : public Initiator {
 public:
  std::optional<InitiatorStart> start(const InitiatorInput& in) override;
};

/// A step after the start while no restart is pending, with the time since the previous step.
struct GapInput {
  TrackConfig config;
  std::int64_t index = 0;
  double t = 0.0;
  double dt = 0.0;  ///< the time since the previous step
};

/// A fix the filter was offered, after its update (or rejection).
struct RestartInput {
  TrackConfig config;
  std::int64_t index = 0;
  double t = 0.0;
  bool rejected = false;  ///< rejected by the gate or the speed bound
  /// Rejected, or outside the prediction under its dominant component alone (NIS above the
  /// chi2_2 99.9 % quantile).
  bool suspect = false;
  double nis = std::numeric_limits<double>::quiet_NaN();
  double nis_dominant = std::numeric_limits<double>::quiet_NaN();
  std::int64_t suspects = 0;  ///< consecutive suspect fixes up to this one (0: not suspect)
  double run_span = 0.0;      ///< t minus the time of the run's first suspect fix
  TrackerCounters counters;   ///< as of this fix
};

/// What the Tracker does after a fix. from_run: try the restart from the line through the run
/// of suspect fixes (it needs consistent_fixes > 0 and lost_rejections > 0 in the config, which
/// keep that run, and at least consistent_fixes suspects; the Tracker restarts only if the line
/// fits the fixes and lies outside the filter's 99 % region). search: otherwise a lost-track
/// restart, a new start from the fixes after this one (the initiator).
struct RestartDecision {
  bool from_run = false;
  bool search = false;
};

/// Decides when the filter restarts.
class RestartPolicy {
 public:
  virtual ~RestartPolicy() = default;
  /// Asked at every step after the start while no restart is pending; true: a new start from
  /// the fixes at and after this step (TrackerRow::reinit; the built-in: dt > reinit_gap).
  virtual bool after_gap(const GapInput& in) = 0;
  virtual RestartDecision after_fix(const RestartInput& in) = 0;
};

/// TrackConfig's restarts: after a gap longer than reinit_gap; after lost_rejections suspect
/// fixes in a row; from consistent_fixes consistent suspect fixes spanning consistent_span.
class BuiltinRestartPolicy : public RestartPolicy {
 public:
  bool after_gap(const GapInput& in) override;
  RestartDecision after_fix(const RestartInput& in) override;
};

}  // namespace kse

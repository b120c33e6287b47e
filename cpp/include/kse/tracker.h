// SPDX-License-Identifier: Apache-2.0
#pragma once
/// The online runner: kse::Tracker takes one step at a time (a time stamp, a fix or none, its
/// car-frame noise mixture) and holds the whole logic of run_track (kse/track.h): the robust
/// start from the fixes, gating, the time-correlated fix-error state, the restart after a gap,
/// the lost-track and consistent-suspect-fix restarts and the exact credibility when the ground
/// truth of a step is given. run_track is a loop over a Tracker and gives the same results bit
/// for bit. Units: metres, seconds, radians; positions in the inertial frame.
///
/// Latency (docs/filters.md, "Online"): a start from the fixes (the first one, and a restart
/// after a gap or a lost track) is decided by a line fit through the fixes that follow its
/// anchor, up to 2 init_window seconds of them. Until it is decided the Tracker keeps those steps
/// and step() returns a provisional row (final = false); once decided it replays them, and their
/// final rows (the start's fit bridged back over the steps before it) come out of pop_final().
/// Every other step is final at once: step() returns its final row, which pop_final() also
/// returns, so that a caller who reads only pop_final() sees every step exactly once, in order.

#include <Eigen/Core>
#include <cstdint>
#include <memory>
#include <optional>
#include <vector>

#include "kse/track.h"
#include "kse/track_components.h"

namespace kse {

/// One step's output (one row of TrackResult).
struct TrackerRow {
  std::int64_t index = 0;  ///< the step's number, 0 at the first step (after reset())
  double t = 0.0;
  /// false: provisional (a start is pending, or predict()); the final row comes later.
  bool final = false;
  Vec5 state = Vec5::Constant(std::numeric_limits<double>::quiet_NaN());  ///< NaN: none yet
  Mat5 cov = Mat5::Constant(std::numeric_limits<double>::quiet_NaN());
  bool has_fix = false;
  bool rejected = false;     ///< the fix was offered and rejected (by the gate or the speed bound)
  bool initialized = false;  ///< the filter was running at this step
  bool reinit = false;       ///< the filter restarted here after a gap
  bool restarted = false;    ///< the filter restarted here after losing the track
  bool restarted_consistent = false;                      ///< ... from consistent suspect fixes
  bool coasted = false;                                   ///< prediction only, awaiting a restart
  double nis = std::numeric_limits<double>::quiet_NaN();  ///< NaN where no fix was offered
  double noise_scale = 1.0;  ///< the fixes' noise scale in force (TrackConfig::noise_scale_window)
  /// The gate's statistic (detail: NIS for chi2, least pair d2 for mixture_chi2, distance over
  /// the threshold sum for gm) and the value above which it rejects; NaN without a gate.
  double gate_statistic = std::numeric_limits<double>::quiet_NaN();
  double gate_threshold = std::numeric_limits<double>::quiet_NaN();
  /// With the step's ground truth, on initialised rows (NaN otherwise): |gt - estimate|, the
  /// paper's level, the exact level and the position NEES (kse::evaluate_step, the function
  /// evaluate_track calls per step).
  bool has_ground_truth = false;
  double error = std::numeric_limits<double>::quiet_NaN();
  double level = std::numeric_limits<double>::quiet_NaN();
  double level_exact = std::numeric_limits<double>::quiet_NaN();
  double nees = std::numeric_limits<double>::quiet_NaN();
  /// With TrackerOptions::position_mixture: the position distribution the row reports (the GSF's
  /// bank mixture; one Gaussian for the SPF, a bridged or a copied row).
  std::vector<double> mixture_weights;
  std::vector<Vec2> mixture_means;
  std::vector<Mat2> mixture_covs;
  /// With TrackerOptions::position_distribution, on initialised final rows: the distribution
  /// evaluate_step scores the truth against (run_track keeps it in TrackResult::position).
  std::optional<PositionDistribution> position;
  TrackerCounters counters;  ///< as of this step
};

/// Options of a Tracker beyond the TrackConfig.
struct TrackerOptions {
  /// Every fix comes with error_sigma, the time-correlated part of its error (run_track's
  /// error_sigma); TrackConfig::error_share must then be 0.
  bool error_sigma = false;
  bool position_mixture = false;  ///< rows carry the position mixture (TrackerRow)
  /// While a start is pending, step() returns the filter's last final state coasted to the step
  /// (an estimate; its final row may differ); false: a row with NaN state (run_track: it never
  /// reads them).
  bool provisional = true;
  /// The components (kse/track_components.h); null = the built-in of TrackConfig. A copy of
  /// the Tracker shares them (the same objects); to_bytes() throws InvalidArgument with one that
  /// is not a Builtin* (exactly that type): a checkpoint holds no user code.
  std::shared_ptr<Gate> gate = nullptr;
  std::shared_ptr<Initiator> initiator = nullptr;
  std::shared_ptr<RestartPolicy> restart = nullptr;
  /// Final initialised rows carry their PositionDistribution (TrackerRow::position; run_track
  /// sets it). Not part of a checkpoint: to_bytes throws InvalidArgument with it.
  bool position_distribution = false;
};

/// The online runner (see the top of this header). Copyable (value semantics: a copy resumes
/// bit for bit as the original; its components are shared, not copied) and serialisable
/// (to_bytes / from_bytes) for checkpoints. An exception thrown by a component propagates out of
/// step() / finish() and leaves the Tracker in an unspecified state: reset() it.
class Tracker {
 public:
  using MixtureRows = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

  /// Throws InvalidArgument naming the field unless config.check() passes (and, with
  /// options.error_sigma, error_share = 0).
  explicit Tracker(const TrackConfig& config, const TrackerOptions& options = {});
  Tracker(const Tracker& other);
  Tracker(Tracker&& other) noexcept;
  Tracker& operator=(const Tracker& other);
  Tracker& operator=(Tracker&& other) noexcept;
  ~Tracker();

  /// One step: t finite and after the previous step's; fix (inertial) or none; mixture (K, 4)
  /// rows (w, sigma_x, sigma_y, rho) in the car frame, as run_track's (every fix the same K;
  /// ignored, and may be empty, without a fix); error_sigma (m) with TrackerOptions::error_sigma
  /// where there is a fix (NaN otherwise); ground_truth (inertial) for the evaluation. Returns the
  /// step's row: final, or provisional while a start is pending. Throws InvalidArgument naming
  /// the argument (t, fix, mixture, error_sigma, ground_truth); the Tracker is then unchanged.
  TrackerRow step(double t, const std::optional<Vec2>& fix,
                  const Eigen::Ref<const MixtureRows>& mixture,
                  double error_sigma = std::numeric_limits<double>::quiet_NaN(),
                  const std::optional<Vec2>& ground_truth = std::nullopt);
  /// The next final row not yet popped, in step order; false when there is none. The Tracker
  /// keeps every final row until it is popped: a caller who reads only step() should still
  /// pop (or take_final()) now and then, or the queue grows with the drive.
  bool pop_final(TrackerRow& row);
  /// Every final row not yet popped.
  [[nodiscard]] std::vector<TrackerRow> take_final();
  /// The end of the drive: decides every pending start from the steps seen (as run_track does
  /// at the end of its traversal) and makes every row final. step() then throws until reset().
  void finish();
  /// The pose at t (after the last step) predicted from the filter's last final step, without
  /// changing the Tracker: the prior of a step at t without a fix. A row with NaN state before
  /// the filter has started. Throws InvalidArgument (t) unless t is after the last step.
  [[nodiscard]] TrackerRow predict(double t) const;
  /// Back to the state of a new Tracker with the same configuration.
  void reset();

  [[nodiscard]] const TrackConfig& config() const;
  [[nodiscard]] const TrackerOptions& options() const;
  [[nodiscard]] TrackerCounters counters() const;
  [[nodiscard]] std::int64_t steps() const;          ///< steps taken since reset()
  [[nodiscard]] std::int64_t pending_steps() const;  ///< steps whose final row is not out yet
  /// The first initialised step (run_track's start; -1 before the filter has started).
  [[nodiscard]] std::int64_t start_index() const;
  [[nodiscard]] bool finished() const;

  /// A checkpoint: everything the Tracker holds, as bytes (this build's layout, little-endian
  /// doubles); from_bytes rebuilds a Tracker that continues bit for bit. Throws InvalidArgument
  /// ("bytes: ...") on bytes that are not such a checkpoint. to_bytes throws InvalidArgument
  /// ("to_bytes: a Tracker with a custom gate cannot be checkpointed") with a component that is
  /// not a built-in, or with TrackerOptions::position_distribution; from_bytes gives a Tracker
  /// without components (the built-ins) and without position_distribution.
  [[nodiscard]] std::vector<std::uint8_t> to_bytes() const;
  [[nodiscard]] static Tracker from_bytes(const std::uint8_t* data, std::size_t size);
  [[nodiscard]] static Tracker from_bytes(const std::vector<std::uint8_t>& bytes);

 private:
  class Impl;
  explicit Tracker(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace kse

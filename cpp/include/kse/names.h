// SPDX-License-Identifier: Apache-2.0
#pragma once
/// The canonical names of the filter options (FilterKind, GatingMode, MergeCriterion): the one
/// table that the Python bindings (enum members), the apps' and the Python CLIs' choices and the
/// error messages take them from. parse_* throw kse::InvalidArgument naming the option, e.g.
/// "filter: must be 'spf' or 'gsf', got 'ekf'".

#include <array>
#include <string>
#include <string_view>

#include "kse/gsf.h"
#include "kse/track.h"

namespace kse {

/// One enumerator and its name.
template <class E>
struct NamedValue {
  E value;
  std::string_view name;
};

/// Names in declaration order (the order of the CLI choices and the Python enum members).
inline constexpr std::array<NamedValue<FilterKind>, 2> kFilterKindNames{{
    {FilterKind::kSpf, "spf"},
    {FilterKind::kGsf, "gsf"},
}};
inline constexpr std::array<NamedValue<GatingMode>, 4> kGatingModeNames{{
    {GatingMode::kNone, "none"},
    {GatingMode::kChi2, "chi2"},
    {GatingMode::kGm, "gm"},
    {GatingMode::kMixtureChi2, "mixture_chi2"},
}};
inline constexpr std::array<NamedValue<MergeCriterion>, 2> kMergeCriterionNames{{
    {MergeCriterion::kRunnalls, "runnalls"},
    {MergeCriterion::kSalmond, "salmond"},
}};

[[nodiscard]] std::string_view to_string(FilterKind kind);
[[nodiscard]] std::string_view to_string(GatingMode mode);
[[nodiscard]] std::string_view to_string(MergeCriterion criterion);

/// The enumerator named s; throws InvalidArgument "<option>: must be 'a', 'b' or 'c', got 's'"
/// with option = filter, gating and merge respectively.
[[nodiscard]] FilterKind parse_filter_kind(std::string_view s);
[[nodiscard]] GatingMode parse_gating_mode(std::string_view s);
[[nodiscard]] MergeCriterion parse_merge_criterion(std::string_view s);

/// The names of a table joined by sep ("spf|gsf" with sep = "|").
template <class E, std::size_t N>
[[nodiscard]] std::string join_names(const std::array<NamedValue<E>, N>& table,
                                     std::string_view sep) {
  std::string out;
  for (std::size_t i = 0; i < N; ++i) {
    if (i) out += sep;
    out += table[i].name;
  }
  return out;
}

}  // namespace kse

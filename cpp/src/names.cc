// SPDX-License-Identifier: Apache-2.0
#include "kse/names.h"

#include <string>

#include "kse/errors.h"

namespace kse {
namespace {

template <class E, std::size_t N>
std::string_view name_of(const std::array<NamedValue<E>, N>& table, E value) {
  for (const auto& nv : table)
    if (nv.value == value) return nv.name;
  return "?";  // unreachable for a valid enumerator
}

// "'a', 'b' or 'c'"
template <class E, std::size_t N>
std::string quoted_choices(const std::array<NamedValue<E>, N>& table) {
  std::string out;
  for (std::size_t i = 0; i < N; ++i) {
    out += i == 0 ? "" : (i + 1 == N ? " or " : ", ");
    out += "'" + std::string(table[i].name) + "'";
  }
  return out;
}

template <class E, std::size_t N>
E parse(const std::array<NamedValue<E>, N>& table, std::string_view s, const char* option) {
  for (const auto& nv : table)
    if (nv.name == s) return nv.value;
  KSE_CHECK(false, option << ": must be " << quoted_choices(table) << ", got '" << s << "'");
  return table[0].value;  // not reached
}

}  // namespace

std::string_view to_string(FilterKind kind) { return name_of(kFilterKindNames, kind); }
std::string_view to_string(GatingMode mode) { return name_of(kGatingModeNames, mode); }
std::string_view to_string(MergeCriterion criterion) {
  return name_of(kMergeCriterionNames, criterion);
}

FilterKind parse_filter_kind(std::string_view s) { return parse(kFilterKindNames, s, "filter"); }
GatingMode parse_gating_mode(std::string_view s) { return parse(kGatingModeNames, s, "gating"); }
MergeCriterion parse_merge_criterion(std::string_view s) {
  return parse(kMergeCriterionNames, s, "merge");
}

}  // namespace kse

// SPDX-License-Identifier: Apache-2.0
#include "kse/names.h"

#include <gtest/gtest.h>

#include <string>

#include "kse/errors.h"

namespace {

// The names the paper's Table I and the documentation use, written out independently.
TEST(Names, ToStringGivesTheDocumentedNames) {
  EXPECT_EQ(kse::to_string(kse::FilterKind::kSpf), "spf");
  EXPECT_EQ(kse::to_string(kse::FilterKind::kGsf), "gsf");
  EXPECT_EQ(kse::to_string(kse::GatingMode::kNone), "none");
  EXPECT_EQ(kse::to_string(kse::GatingMode::kChi2), "chi2");
  EXPECT_EQ(kse::to_string(kse::GatingMode::kGm), "gm");
  EXPECT_EQ(kse::to_string(kse::GatingMode::kMixtureChi2), "mixture_chi2");
  EXPECT_EQ(kse::to_string(kse::MergeCriterion::kRunnalls), "runnalls");
  EXPECT_EQ(kse::to_string(kse::MergeCriterion::kSalmond), "salmond");
}

TEST(Names, ParseInvertsToString) {
  for (const auto& nv : kse::kFilterKindNames)
    EXPECT_EQ(kse::parse_filter_kind(kse::to_string(nv.value)), nv.value);
  for (const auto& nv : kse::kGatingModeNames)
    EXPECT_EQ(kse::parse_gating_mode(kse::to_string(nv.value)), nv.value);
  for (const auto& nv : kse::kMergeCriterionNames)
    EXPECT_EQ(kse::parse_merge_criterion(kse::to_string(nv.value)), nv.value);
}

template <class F>
std::string message_of(F f) {
  try {
    f();
  } catch (const kse::InvalidArgument& e) {
    return e.what();
  }
  return "(no exception)";
}

TEST(Names, BadNamesNameTheOptionAndTheChoices) {
  EXPECT_EQ(message_of([] { (void)kse::parse_filter_kind("ekf"); }),
            "filter: must be 'spf' or 'gsf', got 'ekf'");
  EXPECT_EQ(message_of([] { (void)kse::parse_gating_mode("GM"); }),
            "gating: must be 'none', 'chi2', 'gm' or 'mixture_chi2', got 'GM'");
  EXPECT_EQ(message_of([] { (void)kse::parse_merge_criterion(""); }),
            "merge: must be 'runnalls' or 'salmond', got ''");
}

TEST(Names, JoinNames) {
  EXPECT_EQ(kse::join_names(kse::kGatingModeNames, "|"), "none|chi2|gm|mixture_chi2");
  EXPECT_EQ(kse::join_names(kse::kFilterKindNames, ", "), "spf, gsf");
}

}  // namespace

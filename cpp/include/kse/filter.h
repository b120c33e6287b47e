// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Umbrella header of the filters (kept so that existing includes compile): the SPF
/// (kse/sr_ukf.h), the GSF (kse/gsf.h) and the whole-traversal runner (kse/track.h).

#include "kse/gsf.h"
#include "kse/sr_ukf.h"
#include "kse/track.h"

// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Umbrella header: everything libkse offers (the optional TorchScript component is kse/torch.h).
#include "kse/ctrv.h"
#include "kse/dkpm.h"
#include "kse/errors.h"
#include "kse/gmm.h"
#include "kse/gsf.h"
#include "kse/names.h"
#include "kse/semantics.h"
#include "kse/sr_ukf.h"
#include "kse/track.h"
#include "kse/track_components.h"
#include "kse/tracker.h"
#include "kse/version.h"

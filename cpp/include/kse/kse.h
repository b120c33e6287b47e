// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Umbrella header: everything libkse offers (the optional TorchScript component is kse/torch.h).
#include "kse/ctrv.h"
#include "kse/dkpm.h"
#include "kse/errors.h"
#include "kse/filter.h"
#include "kse/gmm.h"
#include "kse/names.h"
#include "kse/semantics.h"
#include "kse/version.h"

// SPDX-License-Identifier: Apache-2.0
// Bindings of kse/version.h.
#include "kse/version.h"

#include "common.h"

namespace kse::py {
void bind_version(py::module_& m) { m.attr("__version__") = kse::version(); }
}  // namespace kse::py

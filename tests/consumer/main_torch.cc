// SPDX-License-Identifier: Apache-2.0
// A minimal application linking the installed kse::torch: loading a file that does not exist
// must throw kse::InvalidArgument naming it (the documented contract of KseNetModel).
#include <iostream>
#include <string>

#include "kse/errors.h"
#include "kse/torch.h"

int main() {
  const std::string path = "/nonexistent/kse-consumer-model.pt";
  try {
    const kse::KseNetModel model(path);
  } catch (const kse::InvalidArgument& e) {
    std::cout << "caught: " << e.what() << "\n";
    return std::string(e.what()).find(path) != std::string::npos ? 0 : 1;
  }
  return 1;
}

// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Errors thrown by libkse. Python sees InvalidArgument as ValueError and NumericalError as
/// kse.NumericalError (a RuntimeError subclass).

#include <sstream>
#include <stdexcept>
#include <string>

namespace kse {

/// Bad input: the message names the argument and the rule it broke.
class InvalidArgument : public std::invalid_argument {
 public:
  using std::invalid_argument::invalid_argument;
};

/// A numerical failure that cannot be recovered (e.g. a covariance that stays indefinite).
class NumericalError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// "<name>.<field>" for an option struct's check() messages; an empty name gives "<field>".
inline std::string field_path(const char* name, const char* field) {
  return name == nullptr || *name == '\0' ? std::string(field) : std::string(name) + "." + field;
}

}  // namespace kse

/// KSE_CHECK(cond, "weights must sum to 1, got " << s) throws kse::InvalidArgument.
#define KSE_CHECK(cond, msg)                              \
  do {                                                    \
    if (!(cond)) {                                        \
      std::ostringstream kse_check_oss_;                  \
      kse_check_oss_ << msg;                              \
      throw ::kse::InvalidArgument(kse_check_oss_.str()); \
    }                                                     \
  } while (0)

/// KSE_NUMERIC_CHECK(cond, msg) throws kse::NumericalError.
#define KSE_NUMERIC_CHECK(cond, msg)                     \
  do {                                                   \
    if (!(cond)) {                                       \
      std::ostringstream kse_check_oss_;                 \
      kse_check_oss_ << msg;                             \
      throw ::kse::NumericalError(kse_check_oss_.str()); \
    }                                                    \
  } while (0)

// SPDX-License-Identifier: Apache-2.0
// kse_track: filter a traversal of location fixes and their car-frame error mixtures (CSV) with
// libkse's SPF or GSF, and write the track as CSV. Uses only the public kse headers.
//
// Input CSV (header required): t,x,y,w0,sx0,sy0,rho0[,w1,sx1,sy1,rho1 ...][,gt_x,gt_y]
//   x, y empty or "nan" = no fix at that time stamp.
// Output CSV: t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized[,error,level]
// --stream: the same columns, read from standard input line by line (kse::Tracker), each output
// line written as soon as its step is final.
// --error-correlation FILE: share, tau (and max_sigma) of the fix-error state from the
// error_correlation.json that kse experiment writes beside each model (a small JSON reader below;
// the per-regime keys are read past, as kse track does).
#include <cctype>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <iterator>
#include <limits>
#include <optional>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "kse/kse.h"
#include "kse/names.h"

namespace {

std::string usage() {
  return "usage: kse_track INPUT.csv OUTPUT.csv [--filter " +
         kse::join_names(kse::kFilterKindNames, "|") + "] [--gating " +
         kse::join_names(kse::kGatingModeNames, "|") +
         "]\n"
         "       [--level 1-alpha] [--sigma-accel A] [--sigma-yaw-accel W] [--alpha A] [--beta B]\n"
         "       [--kappa K] [--max-components C] [--prune-weight P] [--merge " +
         kse::join_names(kse::kMergeCriterionNames, "|") +
         "]\n"
         "       [--error-correlation FILE] [--error-share S] [--error-tau SEC]\n"
         "       kse_track --stream [options] < INPUT.csv: CSV lines on standard input, one "
         "output\n"
         "       line per step on standard output as soon as it is final (flushed); a bad line\n"
         "       gets an error line on standard error and is skipped (exit status 1).\n"
         "Defaults: the recommended configuration, --filter gsf --gating mixture_chi2 --level "
         "0.01,\n"
         "with the correlated fix-error state when --error-correlation FILE (the "
         "error_correlation.json\n"
         "that kse experiment writes beside the model: its share, tau and max_sigma) or "
         "--error-share /\n"
         "--error-tau are given (these two win over the file).\n"
         "Input columns: t,x,y,w0,sx0,sy0,rho0[,...][,gt_x,gt_y] (empty x,y = no fix).\n";
}

std::vector<std::string> split(const std::string& line) {
  std::vector<std::string> out;
  std::string cell;
  std::istringstream is(line);
  while (std::getline(is, cell, ',')) {
    while (!cell.empty() && (cell.back() == '\r' || cell.back() == ' ')) cell.pop_back();
    while (!cell.empty() && cell.front() == ' ') cell.erase(0, 1);
    out.push_back(cell);
  }
  if (!line.empty() && line.back() == ',') out.emplace_back();
  return out;
}

double parse(const std::string& s, int line, const std::string& col) {
  if (s.empty() || s == "nan" || s == "NaN") return std::numeric_limits<double>::quiet_NaN();
  char* end = nullptr;
  const double v = std::strtod(s.c_str(), &end);
  KSE_CHECK(end && *end == '\0',
            "input line " << line << ", column " << col << ": not a number: '" << s << "'");
  return v;
}

double number_arg(int& i, int argc, char** argv) {
  KSE_CHECK(i + 1 < argc, argv[i] << ": needs a value");
  char* end = nullptr;
  const double v = std::strtod(argv[++i], &end);
  KSE_CHECK(end && *end == '\0', argv[i - 1] << ": not a number: '" << argv[i] << "'");
  return v;
}

const char* string_arg(int& i, int argc, char** argv) {
  KSE_CHECK(i + 1 < argc, argv[i] << ": needs a value");
  return argv[++i];
}

// ---- --error-correlation FILE: a small JSON reader ---------------------------------------------

/// One JSON value (RFC 8259, plus Python's NaN / Infinity / -Infinity, which json.dump writes).
struct Json {
  enum class Kind { kNull, kBool, kNumber, kString, kArray, kObject } kind = Kind::kNull;
  double number = 0.0;
  std::string text;
  std::vector<Json> items;                            // array
  std::vector<std::pair<std::string, Json>> members;  // object, in file order
};

/// Recursive-descent reader of one JSON document; errors name the byte offset.
class JsonReader {
 public:
  explicit JsonReader(const std::string& s) : s_(s) {}

  Json document() {
    Json v = value(0);
    space();
    if (i_ != s_.size()) fail("unexpected text after the JSON value");
    return v;
  }

 private:
  [[noreturn]] void fail(const std::string& what) const {
    throw kse::InvalidArgument("not valid JSON at byte " + std::to_string(i_) + ": " + what);
  }
  void space() {
    while (i_ < s_.size() && (s_[i_] == ' ' || s_[i_] == '\t' || s_[i_] == '\n' || s_[i_] == '\r'))
      ++i_;
  }
  bool word(const char* w) {
    const std::string t(w);
    if (s_.compare(i_, t.size(), t) != 0) return false;
    i_ += t.size();
    return true;
  }
  Json value(int depth) {
    if (depth > 64) fail("nested too deeply");
    space();
    if (i_ >= s_.size()) fail("a value expected, found the end");
    Json v;
    const char c = s_[i_];
    if (c == '{') return object(depth);
    if (c == '[') return array(depth);
    if (c == '"') {
      v.kind = Json::Kind::kString;
      v.text = string();
    } else if (word("null")) {
      v.kind = Json::Kind::kNull;
    } else if (word("true") || word("false")) {
      v.kind = Json::Kind::kBool;
    } else {
      v.kind = Json::Kind::kNumber;
      v.number = number();
    }
    return v;
  }
  double number() {
    if (word("NaN")) return std::numeric_limits<double>::quiet_NaN();
    if (word("Infinity")) return std::numeric_limits<double>::infinity();
    if (word("-Infinity")) return -std::numeric_limits<double>::infinity();
    const std::size_t start = i_;
    while (i_ < s_.size() && std::string("+-.eE0123456789").find(s_[i_]) != std::string::npos) ++i_;
    const std::string t = s_.substr(start, i_ - start);
    char* end = nullptr;
    const double v = t.empty() ? 0.0 : std::strtod(t.c_str(), &end);
    if (t.empty() || end != t.c_str() + t.size()) {
      i_ = start;
      fail("a value expected");
    }
    return v;
  }
  // The four hex digits after "\\u" as one character: the code point where it is ASCII, else '?'
  // (the keys read here are ASCII; other strings are only skipped).
  char unicode_escape() {
    std::uint32_t cp = 0;
    for (int k = 0; k < 4; ++k, ++i_) {
      const char h = i_ < s_.size() ? s_[i_] : '\0';
      const std::size_t d =
          std::string("0123456789abcdef").find(static_cast<char>(std::tolower(h)));
      if (h == '\0' || d == std::string::npos) fail("a bad \\u escape");
      cp = 16 * cp + static_cast<std::uint32_t>(d);
    }
    return cp < 0x80 ? static_cast<char>(cp) : '?';
  }
  std::string string() {
    std::string out;
    ++i_;  // the opening quote
    while (i_ < s_.size() && s_[i_] != '"') {
      char c = s_[i_++];
      if (c == '\\') {
        if (i_ >= s_.size()) break;
        c = s_[i_++];
        const std::string from = "\"\\/bfnrt", to = "\"\\/\b\f\n\r\t";
        if (c == 'u') {
          c = unicode_escape();
        } else if (from.find(c) != std::string::npos) {
          c = to[from.find(c)];
        } else {
          fail("a bad escape");
        }
      }
      out += c;
    }
    if (i_ >= s_.size()) fail("an unterminated string");
    ++i_;  // the closing quote
    return out;
  }
  Json array(int depth) {
    Json v;
    v.kind = Json::Kind::kArray;
    ++i_;
    space();
    if (i_ < s_.size() && s_[i_] == ']') {
      ++i_;
      return v;
    }
    for (;;) {
      v.items.push_back(value(depth + 1));
      space();
      if (i_ < s_.size() && s_[i_] == ',') {
        ++i_;
      } else if (i_ < s_.size() && s_[i_] == ']') {
        ++i_;
        return v;
      } else {
        fail("',' or ']' expected");
      }
    }
  }
  Json object(int depth) {
    Json v;
    v.kind = Json::Kind::kObject;
    ++i_;
    space();
    if (i_ < s_.size() && s_[i_] == '}') {
      ++i_;
      return v;
    }
    for (;;) {
      space();
      if (i_ >= s_.size() || s_[i_] != '"') fail("a key (a string) expected");
      std::string key = string();
      space();
      if (i_ >= s_.size() || s_[i_] != ':') fail("':' expected");
      ++i_;
      v.members.emplace_back(std::move(key), value(depth + 1));
      space();
      if (i_ < s_.size() && s_[i_] == ',') {
        ++i_;
      } else if (i_ < s_.size() && s_[i_] == '}') {
        ++i_;
        return v;
      } else {
        fail("',' or '}' expected");
      }
    }
  }

  const std::string& s_;
  std::size_t i_ = 0;
};

/// Keys of error_correlation.json beside share, tau and max_sigma: the per-regime sizes and the
/// experiment's choice of error model, which kse localize reads and kse track (like this
/// program) reads past (python/kse/track/configure.py, REGIME_KEYS).
const char* const kRegimeKeys[] = {"regime_sigma", "regime_scale",  "regime_fit",
                                   "regime_base",  "regime_scales", "regime_refine",
                                   "share_loss",   "regime_loss",   "error_model"};

/// A number field of the file ("share must be a number, got ...").
double json_number(const Json& v, const std::string& key, bool null_is_inf) {
  if (null_is_inf && v.kind == Json::Kind::kNull) return std::numeric_limits<double>::infinity();
  KSE_CHECK(v.kind == Json::Kind::kNumber,
            key << " must be a number" << (null_is_inf ? " (or null: infinite)" : ""));
  return v.number;
}

/// The file's error_model and regime_sigma checked as kse track checks them.
void check_regime_keys(const Json& doc) {
  const Json* model = nullptr;
  const Json* sizes = nullptr;
  for (const auto& [key, v] : doc.members) {
    if (key == "error_model") model = &v;
    if (key == "regime_sigma") sizes = &v;
  }
  const bool ok_model =
      model == nullptr || (model->kind == Json::Kind::kString &&
                           (model->text == "regime" || model->text == "correlated"));
  KSE_CHECK(ok_model, "error_model: must be 'regime' or 'correlated'");
  if (sizes == nullptr || sizes->kind == Json::Kind::kNull ||
      (model && model->text == "correlated"))
    return;
  bool ok = sizes->kind == Json::Kind::kArray && !sizes->items.empty();
  for (const Json& s : sizes->items)
    ok = ok && s.kind == Json::Kind::kNumber && std::isfinite(s.number) && s.number > 0.0;
  KSE_CHECK(ok, "regime_sigma: must be a list of sizes > 0 m");
}

/// cfg's error_share, error_tau and (when the file has it) error_max_sigma from the
/// error_correlation.json at path (docs/filters.md); errors name the flag and the file.
void read_error_correlation(const std::string& path, kse::TrackConfig& cfg) {
  const std::string flag = "--error-correlation " + path + ": ";
  std::ifstream in(path, std::ios::binary);
  KSE_CHECK(in, flag << "cannot open");
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  try {
    const Json doc = JsonReader(text).document();
    KSE_CHECK(doc.kind == Json::Kind::kObject,
              "must be a JSON object {\"share\": ..., \"tau\": ...}");
    check_regime_keys(doc);
    std::optional<double> share, tau, max_sigma;
    for (const auto& [key, v] : doc.members) {
      if (key == "share") {
        share = json_number(v, key, false);
      } else if (key == "tau") {
        tau = json_number(v, key, true);
      } else if (key == "max_sigma") {
        if (v.kind != Json::Kind::kNull) max_sigma = json_number(v, key, false);
      } else {
        bool regime = false;
        for (const char* k : kRegimeKeys) regime = regime || key == k;
        KSE_CHECK(regime, "unknown field '"
                              << key << "'; expected share, tau, max_sigma (one "
                              << "model's file, as models/k3/error_correlation.json)");
      }
    }
    KSE_CHECK(share && tau, (share ? "tau" : "share") << " is required");
    KSE_CHECK(*share >= 0.0 && *share < 1.0, "share must lie in [0, 1), got " << *share);
    KSE_CHECK(*tau > 0.0, "tau must be > 0 seconds (inf allowed), got " << *tau);
    cfg.error_share = *share;
    cfg.error_tau = *tau;
    if (max_sigma) cfg.error_max_sigma = *max_sigma;
  } catch (const kse::InvalidArgument& e) {
    throw kse::InvalidArgument(flag + e.what());
  }
}

/// The fix-error options: --error-correlation FILE, and --error-share / --error-tau, which win
/// over the file (as in kse track).
struct ErrorArgs {
  std::string file;
  std::optional<double> share, tau;
};

/// Options into cfg and err, the two file names into pos, --stream into stream; false after
/// --help.
bool parse_args(int argc, char** argv, kse::TrackConfig& cfg, ErrorArgs& err,
                std::vector<std::string>& pos, bool& stream) {
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "-h" || a == "--help") {
      std::cout << usage();
      return false;
    } else if (a == "--filter") {
      cfg.filter = kse::parse_filter_kind(string_arg(i, argc, argv));
    } else if (a == "--gating") {
      cfg.gating = kse::parse_gating_mode(string_arg(i, argc, argv));
    } else if (a == "--merge") {
      cfg.gsf.merge = kse::parse_merge_criterion(string_arg(i, argc, argv));
    } else if (a == "--level") {
      cfg.reject_level = number_arg(i, argc, argv);
    } else if (a == "--sigma-accel") {
      cfg.process_noise.sigma_accel = number_arg(i, argc, argv);
    } else if (a == "--sigma-yaw-accel") {
      cfg.process_noise.sigma_yaw_accel = number_arg(i, argc, argv);
    } else if (a == "--alpha") {
      cfg.sigma_points.alpha = number_arg(i, argc, argv);
    } else if (a == "--beta") {
      cfg.sigma_points.beta = number_arg(i, argc, argv);
    } else if (a == "--kappa") {
      cfg.sigma_points.kappa = number_arg(i, argc, argv);
    } else if (a == "--max-components") {
      cfg.gsf.max_components = static_cast<int>(number_arg(i, argc, argv));
    } else if (a == "--prune-weight") {
      cfg.gsf.prune_weight = number_arg(i, argc, argv);
    } else if (a == "--error-correlation") {
      err.file = string_arg(i, argc, argv);
    } else if (a == "--error-share") {
      err.share = number_arg(i, argc, argv);
    } else if (a == "--error-tau") {
      err.tau = number_arg(i, argc, argv);
    } else if (a == "--stream") {
      stream = true;
    } else {
      KSE_CHECK(a.empty() || a[0] != '-', a << ": unknown option");
      pos.push_back(a);
    }
  }
  return true;
}

/// The columns of the input CSV: the header's names, k mixture components, ground truth or not.
struct Layout {
  std::vector<std::string> head;
  std::size_t k = 0, mix_cols = 0;
  bool has_gt = false;
};

Layout parse_header(const std::string& line, const std::string& where) {
  Layout l;
  l.head = split(line);
  KSE_CHECK(l.head.size() >= 7 && l.head[0] == "t" && l.head[1] == "x" && l.head[2] == "y",
            where << ": header must start with t,x,y,w0,sx0,sy0,rho0");
  l.has_gt = l.head.size() >= 9 && l.head[l.head.size() - 2] == "gt_x" && l.head.back() == "gt_y";
  l.mix_cols = l.head.size() - 3 - (l.has_gt ? 2 : 0);
  KSE_CHECK(l.mix_cols % 4 == 0 && l.mix_cols >= 4,
            where << ": after t,x,y there must be 4 columns (w,sx,sy,rho) per component");
  l.k = l.mix_cols / 4;
  return l;
}

/// One data line: t, the fix (x, y), the k mixture rows and the ground truth (NaN without).
struct Row {
  double t = 0.0, fix[2] = {0.0, 0.0}, gt[2] = {0.0, 0.0};
  std::vector<double> mix;
};

Row parse_row(const Layout& l, const std::string& line, int lineno, const std::string& where) {
  const std::vector<std::string> c = split(line);
  KSE_CHECK(c.size() == l.head.size(), where << ": line " << lineno << " has " << c.size()
                                             << " columns, the header " << l.head.size());
  Row r;
  r.t = parse(c[0], lineno, l.head[0]);
  r.fix[0] = parse(c[1], lineno, l.head[1]);
  r.fix[1] = parse(c[2], lineno, l.head[2]);
  for (size_t j = 0; j < l.mix_cols; ++j) r.mix.push_back(parse(c[3 + j], lineno, l.head[3 + j]));
  if (l.has_gt) {
    r.gt[0] = parse(c[3 + l.mix_cols], lineno, "gt_x");
    r.gt[1] = parse(c[4 + l.mix_cols], lineno, "gt_y");
  }
  return r;
}

/// The input CSV: time stamps, fixes (x, y), k mixture components per row, ground truth.
struct Input {
  std::vector<double> t, fix, mix, gt;
  std::size_t k = 0;
  bool has_gt = false;
};

Input read_input(const std::string& path) {
  std::ifstream in(path);
  KSE_CHECK(in, path << ": cannot open");
  std::string line;
  KSE_CHECK(std::getline(in, line), path << ": empty file");
  const Layout l = parse_header(line, path);
  Input d;
  d.has_gt = l.has_gt;
  d.k = l.k;
  int lineno = 1;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.empty() || line == "\r") continue;
    const Row r = parse_row(l, line, lineno, path);
    d.t.push_back(r.t);
    d.fix.insert(d.fix.end(), r.fix, r.fix + 2);
    d.mix.insert(d.mix.end(), r.mix.begin(), r.mix.end());
    if (d.has_gt) d.gt.insert(d.gt.end(), r.gt, r.gt + 2);
  }
  KSE_CHECK(!d.t.empty(), path << ": no data rows");
  return d;
}

const char* output_header(bool has_gt) {
  return has_gt ? "t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized,error,level\n"
                : "t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized\n";
}

/// One output line (full precision).
void write_row(std::ostream& out, double t, const kse::Vec5& s, const kse::Mat5& p, bool rejected,
               bool initialized, const double* error_level) {
  out << t;
  for (int j = 0; j < 5; ++j) out << "," << s(j);
  out << "," << p(0, 0) << "," << p(0, 1) << "," << p(1, 1) << "," << int(rejected) << ","
      << int(initialized);
  if (error_level) out << "," << error_level[0] << "," << error_level[1];
  out << "\n";
}

/// Writes the track CSV atomically (a temporary file renamed over path).
void write_output(const std::string& path, const Input& d, const kse::TrackResult& r) {
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp);
    KSE_CHECK(out, path << ": cannot write");
    out << output_header(d.has_gt) << std::setprecision(17);
    for (Eigen::Index i = 0; i < static_cast<Eigen::Index>(d.t.size()); ++i) {
      const double el[2] = {d.has_gt ? r.error(i) : 0.0, d.has_gt ? r.level(i) : 0.0};
      write_row(out, d.t[i], r.states.row(i).transpose(), r.covs[i], r.rejected[i],
                r.initialized[i], d.has_gt ? el : nullptr);
    }
    KSE_CHECK(out.good(), path << ": write failed");
  }
  KSE_CHECK(std::rename(tmp.c_str(), path.c_str()) == 0, path << ": cannot rename");
}

/// The final rows the tracker has, written and flushed (error and level 0 where the row is not
/// initialised, as in the file output).
void write_final(kse::Tracker& tr, bool has_gt) {
  kse::TrackerRow row;
  while (tr.pop_final(row)) {
    const double el[2] = {row.initialized ? row.error : 0.0, row.initialized ? row.level : 0.0};
    write_row(std::cout, row.t, row.state, row.cov, row.rejected, row.initialized,
              has_gt ? el : nullptr);
  }
  std::cout.flush();
}

/// --stream: CSV lines on standard input (a header, then one line per step), one output line per
/// step on standard output as soon as it is final; a bad line gets an error line on standard
/// error and is skipped. Returns 1 if any line was bad, else 0.
int run_stream(const kse::TrackConfig& cfg) {
  std::string line;
  if (!std::getline(std::cin, line)) {
    std::cerr << "kse_track: error: standard input: empty (no header)\n";
    return 2;
  }
  const Layout l = parse_header(line, "standard input");
  kse::Tracker tr(cfg);
  std::cout << output_header(l.has_gt) << std::setprecision(17);
  std::cout.flush();
  int lineno = 1, bad = 0;
  while (std::getline(std::cin, line)) {
    ++lineno;
    if (line.empty() || line == "\r") continue;
    try {
      const Row r = parse_row(l, line, lineno, "standard input");
      std::optional<kse::Vec2> fix, gt;
      if (!std::isnan(r.fix[0]) || !std::isnan(r.fix[1])) fix = kse::Vec2(r.fix[0], r.fix[1]);
      if (l.has_gt) gt = kse::Vec2(r.gt[0], r.gt[1]);
      const Eigen::Map<const kse::Tracker::MixtureRows> m(r.mix.data(),
                                                          static_cast<Eigen::Index>(l.k), 4);
      (void)tr.step(r.t, fix, m, std::numeric_limits<double>::quiet_NaN(), gt);
    } catch (const std::exception& e) {
      ++bad;
      std::cerr << "kse_track: error: standard input, line " << lineno << ": " << e.what()
                << " (line skipped)\n";
      std::cerr.flush();
    }
    write_final(tr, l.has_gt);
  }
  tr.finish();
  write_final(tr, l.has_gt);
  return bad > 0 ? 1 : 0;
}

/// The first line printed: the configuration and whether it is the recommended one.
std::string configuration_line(const kse::TrackConfig& cfg, const ErrorArgs& err) {
  const bool recommended = cfg.filter == kse::FilterKind::kGsf &&
                           cfg.gating == kse::GatingMode::kMixtureChi2 && cfg.reject_level == 0.01;
  const bool from_file = !err.file.empty() && !err.share;  // the share is the file's
  std::ostringstream os;
  os << "kse_track: configuration: " << kse::to_string(cfg.filter) << ", "
     << (cfg.gating == kse::GatingMode::kNone
             ? std::string("no gate")
             : std::string(kse::to_string(cfg.gating)) + " gate at " +
                   std::to_string(100.0 * cfg.reject_level) + " %")
     << ", "
     << (cfg.error_share > 0.0 ? "fix-error correlation share " + std::to_string(cfg.error_share) +
                                     ", tau " + std::to_string(cfg.error_tau) + " s" +
                                     (from_file ? " (from " + err.file + ")" : std::string())
         : from_file ? "white fix errors (share 0 in " + err.file + ")"
                     : std::string("white fix errors (no --error-share)"))
     << " -- "
     << (recommended ? (cfg.error_share > 0.0 ? "the recommended configuration"
                                              : "the recommended configuration without "
                                                "its correlated fix-error state")
                     : "not the recommended gsf + mixture_chi2 at 1 %")
     << "\n";
  return os.str();
}

int run(int argc, char** argv) {
  std::vector<std::string> pos;
  kse::TrackConfig cfg;
  // the recommended configuration, as kse track and kse localize default to it
  cfg.filter = kse::FilterKind::kGsf;
  cfg.gating = kse::GatingMode::kMixtureChi2;
  cfg.reject_level = 0.01;
  bool stream = false;
  ErrorArgs err;
  if (!parse_args(argc, argv, cfg, err, pos, stream)) return 0;
  if (pos.size() != (stream ? 0u : 2u)) {
    std::cerr << usage();
    return 2;
  }
  if (!err.file.empty()) read_error_correlation(err.file, cfg);
  if (err.share) cfg.error_share = *err.share;
  if (err.tau) cfg.error_tau = *err.tau;
  // --stream: standard output is the track alone; the configuration line goes to stderr.
  (stream ? std::cerr : std::cout) << configuration_line(cfg, err);
  if (stream) return run_stream(cfg);
  const Input d = read_input(pos[0]);
  const auto n = static_cast<Eigen::Index>(d.t.size());
  using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
  using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;
  const Eigen::Map<const Eigen::VectorXd> tm(d.t.data(), n);
  const Eigen::Map<const RowsX2> fm(d.fix.data(), n, 2);
  const Eigen::Map<const RowsX4> mm(d.mix.data(), n * static_cast<Eigen::Index>(d.k), 4);
  const Eigen::Map<const RowsX2> gm(d.has_gt ? d.gt.data() : nullptr, d.has_gt ? n : 0, 2);
  const kse::TrackResult r = kse::run_track(tm, fm, mm, cfg, gm);
  write_output(pos[1], d, r);
  std::cout << "kse_track " << kse::version() << ": " << n << " steps, " << r.n_fixes
            << " fixes, n_r = " << r.n_r;
  if (d.has_gt) {
    std::cout << ", d_err = " << r.d_err << " m, credibility 68.3/95.4/99.7 = " << r.credibility(0)
              << "/" << r.credibility(1) << "/" << r.credibility(2);
  }
  std::cout << "\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const std::exception& e) {
    std::cerr << "kse_track: error: " << e.what() << "\n";
    return 2;
  }
}

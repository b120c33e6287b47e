// SPDX-License-Identifier: Apache-2.0
// kse_track: filter a traversal of location fixes and their car-frame error mixtures (CSV) with
// libkse's SPF or GSF, and write the track as CSV. Uses only the public kse headers.
//
// Input CSV (header required): t,x,y,w0,sx0,sy0,rho0[,w1,sx1,sy1,rho1 ...][,gt_x,gt_y]
//   x, y empty or "nan" = no fix at that time stamp.
// Output CSV: t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized[,error,level]
// --stream: the same columns, read from standard input line by line (kse::Tracker), each output
// line written as soon as its step is final.
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <limits>
#include <optional>
#include <sstream>
#include <string>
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
         "       [--error-share S] [--error-tau SEC]\n"
         "       kse_track --stream [options] < INPUT.csv: CSV lines on standard input, one "
         "output\n"
         "       line per step on standard output as soon as it is final (flushed); a bad line\n"
         "       gets an error line on standard error and is skipped (exit status 1).\n"
         "Defaults: the recommended configuration, --filter gsf --gating mixture_chi2 --level "
         "0.01,\n"
         "with the correlated fix-error state when --error-share / --error-tau are given (the "
         "share and tau\n"
         "of the error_correlation.json that kse experiment writes beside the model).\n"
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

/// Options into cfg, the two file names into pos, --stream into stream; false after --help.
bool parse_args(int argc, char** argv, kse::TrackConfig& cfg, std::vector<std::string>& pos,
                bool& stream) {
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
    } else if (a == "--error-share") {
      cfg.error_share = number_arg(i, argc, argv);
    } else if (a == "--error-tau") {
      cfg.error_tau = number_arg(i, argc, argv);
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

int run(int argc, char** argv) {
  std::vector<std::string> pos;
  kse::TrackConfig cfg;
  // the recommended configuration, as kse track and kse localize default to it
  cfg.filter = kse::FilterKind::kGsf;
  cfg.gating = kse::GatingMode::kMixtureChi2;
  cfg.reject_level = 0.01;
  bool stream = false;
  if (!parse_args(argc, argv, cfg, pos, stream)) return 0;
  if (pos.size() != (stream ? 0u : 2u)) {
    std::cerr << usage();
    return 2;
  }
  const bool recommended = cfg.filter == kse::FilterKind::kGsf &&
                           cfg.gating == kse::GatingMode::kMixtureChi2 && cfg.reject_level == 0.01;
  // --stream: standard output is the track alone; the configuration line goes to stderr.
  std::ostream& info = stream ? std::cerr : std::cout;
  info << "kse_track: configuration: " << kse::to_string(cfg.filter) << ", "
       << (cfg.gating == kse::GatingMode::kNone
               ? std::string("no gate")
               : std::string(kse::to_string(cfg.gating)) + " gate at " +
                     std::to_string(100.0 * cfg.reject_level) + " %")
       << ", "
       << (cfg.error_share > 0.0
               ? "fix-error correlation share " + std::to_string(cfg.error_share) + ", tau " +
                     std::to_string(cfg.error_tau) + " s"
               : std::string("white fix errors (no --error-share)"))
       << " -- "
       << (recommended ? (cfg.error_share > 0.0 ? "the recommended configuration"
                                                : "the recommended configuration without "
                                                  "its correlated fix-error state")
                       : "not the recommended gsf + mixture_chi2 at 1 %")
       << "\n";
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

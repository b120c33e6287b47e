// SPDX-License-Identifier: Apache-2.0
// kse_track: filter a traversal of location fixes and their car-frame error mixtures (CSV) with
// libkse's SPF or GSF, and write the track as CSV. Uses only the public kse headers.
//
// Input CSV (header required): t,x,y,w0,sx0,sy0,rho0[,w1,sx1,sy1,rho1 ...][,gt_x,gt_y]
//   x, y empty or "nan" = no fix at that time stamp.
// Output CSV: t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized[,error,level]
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <limits>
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

/// Options into cfg, the two file names into pos; false after --help.
bool parse_args(int argc, char** argv, kse::TrackConfig& cfg, std::vector<std::string>& pos) {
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
    } else {
      KSE_CHECK(a.empty() || a[0] != '-', a << ": unknown option");
      pos.push_back(a);
    }
  }
  return true;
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
  const std::vector<std::string> head = split(line);
  KSE_CHECK(head.size() >= 7 && head[0] == "t" && head[1] == "x" && head[2] == "y",
            path << ": header must start with t,x,y,w0,sx0,sy0,rho0");
  Input d;
  d.has_gt = head.size() >= 9 && head[head.size() - 2] == "gt_x" && head.back() == "gt_y";
  const size_t mix_cols = head.size() - 3 - (d.has_gt ? 2 : 0);
  KSE_CHECK(mix_cols % 4 == 0 && mix_cols >= 4,
            path << ": after t,x,y there must be 4 columns (w,sx,sy,rho) per component");
  d.k = mix_cols / 4;
  int lineno = 1;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.empty() || line == "\r") continue;
    const std::vector<std::string> c = split(line);
    KSE_CHECK(c.size() == head.size(), path << ": line " << lineno << " has " << c.size()
                                            << " columns, the header " << head.size());
    d.t.push_back(parse(c[0], lineno, head[0]));
    d.fix.push_back(parse(c[1], lineno, head[1]));
    d.fix.push_back(parse(c[2], lineno, head[2]));
    for (size_t j = 0; j < mix_cols; ++j) d.mix.push_back(parse(c[3 + j], lineno, head[3 + j]));
    if (d.has_gt) {
      d.gt.push_back(parse(c[3 + mix_cols], lineno, "gt_x"));
      d.gt.push_back(parse(c[4 + mix_cols], lineno, "gt_y"));
    }
  }
  KSE_CHECK(!d.t.empty(), path << ": no data rows");
  return d;
}

/// Writes the track CSV atomically (a temporary file renamed over path).
void write_output(const std::string& path, const Input& d, const kse::TrackResult& r) {
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp);
    KSE_CHECK(out, path << ": cannot write");
    out << "t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized"
        << (d.has_gt ? ",error,level" : "") << "\n";
    out << std::setprecision(17);
    for (Eigen::Index i = 0; i < static_cast<Eigen::Index>(d.t.size()); ++i) {
      out << d.t[i];
      for (int j = 0; j < 5; ++j) out << "," << r.states(i, j);
      out << "," << r.covs[i](0, 0) << "," << r.covs[i](0, 1) << "," << r.covs[i](1, 1) << ","
          << int(r.rejected[i]) << "," << int(r.initialized[i]);
      if (d.has_gt) out << "," << r.error(i) << "," << r.level(i);
      out << "\n";
    }
    KSE_CHECK(out.good(), path << ": write failed");
  }
  KSE_CHECK(std::rename(tmp.c_str(), path.c_str()) == 0, path << ": cannot rename");
}

int run(int argc, char** argv) {
  std::vector<std::string> pos;
  kse::TrackConfig cfg;
  // the recommended configuration, as kse track and kse localize default to it
  cfg.filter = kse::FilterKind::kGsf;
  cfg.gating = kse::GatingMode::kMixtureChi2;
  cfg.reject_level = 0.01;
  if (!parse_args(argc, argv, cfg, pos)) return 0;
  if (pos.size() != 2) {
    std::cerr << usage();
    return 2;
  }
  const bool recommended = cfg.filter == kse::FilterKind::kGsf &&
                           cfg.gating == kse::GatingMode::kMixtureChi2 && cfg.reject_level == 0.01;
  std::cout << "kse_track: configuration: " << kse::to_string(cfg.filter) << ", "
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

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

#include "kse/filter.h"
#include "kse/kse.h"

namespace {

const char* kUsage =
    "usage: kse_track INPUT.csv OUTPUT.csv [--filter spf|gsf] [--gating "
    "none|chi2|gm|mixture_chi2]\n"
    "       [--level 1-alpha] [--sigma-accel A] [--sigma-yaw-accel W] [--alpha A] [--beta B]\n"
    "       [--kappa K] [--max-components C] [--prune-weight P]\n"
    "Input columns: t,x,y,w0,sx0,sy0,rho0[,...][,gt_x,gt_y] (empty x,y = no fix).\n";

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

int run(int argc, char** argv) {
  std::vector<std::string> pos;
  kse::TrackConfig cfg;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "-h" || a == "--help") {
      std::cout << kUsage;
      return 0;
    } else if (a == "--filter") {
      KSE_CHECK(i + 1 < argc, "--filter: needs a value");
      const std::string v = argv[++i];
      KSE_CHECK(v == "spf" || v == "gsf", "--filter: must be spf or gsf, got " << v);
      cfg.filter = v == "gsf" ? kse::FilterKind::kGsf : kse::FilterKind::kSpf;
    } else if (a == "--gating") {
      KSE_CHECK(i + 1 < argc, "--gating: needs a value");
      const std::string v = argv[++i];
      KSE_CHECK(v == "none" || v == "chi2" || v == "gm" || v == "mixture_chi2",
                "--gating: must be none, chi2, gm or mixture_chi2, got " << v);
      cfg.gating = v == "chi2"           ? kse::GatingMode::kChi2
                   : v == "gm"           ? kse::GatingMode::kGm
                   : v == "mixture_chi2" ? kse::GatingMode::kMixtureChi2
                                         : kse::GatingMode::kNone;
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
    } else {
      KSE_CHECK(a.empty() || a[0] != '-', a << ": unknown option");
      pos.push_back(a);
    }
  }
  if (pos.size() != 2) {
    std::cerr << kUsage;
    return 2;
  }
  std::ifstream in(pos[0]);
  KSE_CHECK(in, pos[0] << ": cannot open");
  std::string line;
  KSE_CHECK(std::getline(in, line), pos[0] << ": empty file");
  const std::vector<std::string> head = split(line);
  KSE_CHECK(head.size() >= 7 && head[0] == "t" && head[1] == "x" && head[2] == "y",
            pos[0] << ": header must start with t,x,y,w0,sx0,sy0,rho0");
  const bool has_gt = head.size() >= 9 && head[head.size() - 2] == "gt_x" && head.back() == "gt_y";
  const size_t mix_cols = head.size() - 3 - (has_gt ? 2 : 0);
  KSE_CHECK(mix_cols % 4 == 0 && mix_cols >= 4,
            pos[0] << ": after t,x,y there must be 4 columns (w,sx,sy,rho) per component");
  const size_t k = mix_cols / 4;
  std::vector<double> t, fix, mix, gt;
  int lineno = 1;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.empty() || line == "\r") continue;
    const std::vector<std::string> c = split(line);
    KSE_CHECK(c.size() == head.size(), pos[0] << ": line " << lineno << " has " << c.size()
                                              << " columns, the header " << head.size());
    t.push_back(parse(c[0], lineno, head[0]));
    fix.push_back(parse(c[1], lineno, head[1]));
    fix.push_back(parse(c[2], lineno, head[2]));
    for (size_t j = 0; j < mix_cols; ++j) mix.push_back(parse(c[3 + j], lineno, head[3 + j]));
    if (has_gt) {
      gt.push_back(parse(c[3 + mix_cols], lineno, "gt_x"));
      gt.push_back(parse(c[4 + mix_cols], lineno, "gt_y"));
    }
  }
  const auto n = static_cast<Eigen::Index>(t.size());
  KSE_CHECK(n >= 1, pos[0] << ": no data rows");
  using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
  using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;
  const Eigen::Map<const Eigen::VectorXd> tm(t.data(), n);
  const Eigen::Map<const RowsX2> fm(fix.data(), n, 2);
  const Eigen::Map<const RowsX4> mm(mix.data(), n * static_cast<Eigen::Index>(k), 4);
  const Eigen::Map<const RowsX2> gm(has_gt ? gt.data() : nullptr, has_gt ? n : 0, 2);
  const kse::TrackResult r = kse::run_track(tm, fm, mm, cfg, gm);

  const std::string tmp = pos[1] + ".tmp";
  {
    std::ofstream out(tmp);
    KSE_CHECK(out, pos[1] << ": cannot write");
    out << "t,x,y,theta,v,theta_dot,p_xx,p_xy,p_yy,rejected,initialized"
        << (has_gt ? ",error,level" : "") << "\n";
    out << std::setprecision(17);
    for (Eigen::Index i = 0; i < n; ++i) {
      out << t[i];
      for (int j = 0; j < 5; ++j) out << "," << r.states(i, j);
      out << "," << r.covs[i](0, 0) << "," << r.covs[i](0, 1) << "," << r.covs[i](1, 1) << ","
          << int(r.rejected[i]) << "," << int(r.initialized[i]);
      if (has_gt) out << "," << r.error(i) << "," << r.level(i);
      out << "\n";
    }
    KSE_CHECK(out.good(), pos[1] << ": write failed");
  }
  KSE_CHECK(std::rename(tmp.c_str(), pos[1].c_str()) == 0, pos[1] << ": cannot rename");
  std::cout << "kse_track " << kse::version() << ": " << n << " steps, " << r.n_fixes
            << " fixes, n_r = " << r.n_r;
  if (has_gt) {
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

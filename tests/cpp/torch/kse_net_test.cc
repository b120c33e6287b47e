// SPDX-License-Identifier: Apache-2.0
// kse::KseNetModel: loading, error paths, output contract. A small model is exported by the
// Python package of the same source tree (KSE_SOURCE_DIR, set by ctest) and this build's _core.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include "kse/dkpm.h"
#include "kse/errors.h"
#include "kse/torch.h"

namespace fs = std::filesystem;

namespace {

fs::path temp_dir() {
  fs::path d = fs::temp_directory_path() / ("kse_torch_test_" + std::to_string(::getpid()));
  fs::create_directories(d);
  return d;
}

// Exports KseNet(k=2, len=16) with kse.net.predictor.export_model; returns the file.
fs::path export_small_model() {
  const char* src = std::getenv("KSE_SOURCE_DIR");
  if (src == nullptr) ADD_FAILURE() << "KSE_SOURCE_DIR is not set (ctest sets it)";
  const fs::path source = src ? fs::path(src) : fs::current_path();
  const fs::path build = fs::read_symlink("/proc/self/exe").parent_path().parent_path();
  const fs::path out = temp_dir() / "small.pt";
  const std::string cmd =
      "PYTHONPATH=" + (source / "python").string() + ":" + (build / "python").string() + " " +
      (source / ".venv/bin/python").string() +
      " -c \"import torch; from kse.net.model import KseNet, ModelConfig; "
      "from kse.net.predictor import export_model; torch.manual_seed(0); "
      "export_model(KseNet(ModelConfig(k=2, len=16, point_widths=(8,), head_widths=(8,))), '" +
      out.string() + "')\"";
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  return out;
}

TEST(KseNetModelTest, PredictsAValidMixtureFromTheCppBuilder) {
  const kse::KseNetModel model(export_small_model().string());
  EXPECT_EQ(model.k(), 2);
  EXPECT_EQ(model.len(), 16);
  EXPECT_NE(model.metadata_json().find("cityscapes-19"), std::string::npos);
  std::mt19937 gen(1);
  std::uniform_real_distribution<float> u(0, 1);
  for (int n : {0, 5, 40}) {
    kse::Keypoints q(n, 2), r(n, 2);
    Eigen::VectorXf s(n);
    std::vector<std::uint8_t> c(static_cast<std::size_t>(n), 13);
    for (int i = 0; i < n; ++i) {
      q(i, 0) = u(gen) * 99;
      q(i, 1) = u(gen) * 99;
    }
    r = q;
    for (int i = 0; i < n; ++i) s(i) = u(gen);
    const kse::Dkpm d = kse::build_dkpm(q, r, s, {100, 100}, {100, 100}, c, c, model.len());
    const Eigen::MatrixXd p = model.predict_params(d);
    ASSERT_EQ(p.rows(), 2);
    EXPECT_NEAR(p.col(0).sum(), 1.0, 1e-6);
    EXPECT_TRUE((p.col(1).array() > 0).all() && (p.col(2).array() > 0).all());
    EXPECT_TRUE((p.col(3).array().abs() < 1).all());
    const kse::Gmm2 g = model.predict(d);
    ASSERT_EQ(g.size(), 2);
    for (int k = 0; k < 2; ++k) {
      EXPECT_NEAR(g.covs()[k](0, 0), p(k, 1) * p(k, 1), 1e-9);
      EXPECT_NEAR(g.covs()[k](0, 1), p(k, 3) * p(k, 1) * p(k, 2), 1e-9);
    }
  }
  const std::vector<std::uint8_t> none;
  const kse::Dkpm wrong = kse::build_dkpm(kse::Keypoints(0, 2), kse::Keypoints(0, 2),
                                          Eigen::VectorXf(0), {10, 10}, {10, 10}, none, none, 8);
  EXPECT_THROW((void)model.predict(wrong), kse::InvalidArgument);
}

// Messages of InvalidArgument thrown by f, or "" if it throws none.
template <class F>
std::string invalid_argument_message(F&& f) {
  try {
    f();
  } catch (const kse::InvalidArgument& e) {
    return e.what();
  }
  return "";
}

TEST(KseNetModelTest, DevicesAgreeWithTheDefaultAndBadDevicesThrow) {
  const std::string path = export_small_model().string();
  const kse::KseNetModel base(path);
  EXPECT_EQ(base.device(), "cpu");
  std::mt19937 gen(3);
  std::uniform_real_distribution<float> u(0, 1);
  const std::int64_t batch = 5;
  std::vector<float> rows(static_cast<std::size_t>(batch * base.len() * kse::kDkpmCols));
  std::vector<std::uint8_t> mask(static_cast<std::size_t>(batch * base.len()));
  for (std::size_t i = 0; i < rows.size(); ++i) {  // class columns hold trainIds
    rows[i] = (i % kse::kDkpmCols >= 5) ? float(gen() % 19) : u(gen);
  }
  for (std::size_t i = 0; i < mask.size(); ++i) mask[i] = (i % 3) != 0;
  const Eigen::MatrixXd want = base.predict_params_batch(rows.data(), mask.data(), batch);
  const bool cuda = invalid_argument_message([&] { kse::KseNetModel(path, "cuda"); }).empty();
  for (const char* dev : {"cpu", "auto", "cuda", "cuda:0"}) {
    if (std::string(dev) != "cpu" && std::string(dev) != "auto" && !cuda) continue;
    const kse::KseNetModel m(path, dev);
    const Eigen::MatrixXd got = m.predict_params_batch(rows.data(), mask.data(), batch);
    if (m.device() == "cpu") {
      EXPECT_EQ(got, want) << dev;  // the same CPU kernels: bit for bit
    } else {
      EXPECT_LT((got - want).cwiseAbs().maxCoeff(), 1e-5) << dev;
    }
  }
  if (!cuda) {  // this machine: no CUDA device, so "auto" is the CPU and "cuda" is refused
    EXPECT_EQ(kse::KseNetModel(path, "auto").device(), "cpu");
    const std::string msg = invalid_argument_message([&] { kse::KseNetModel(path, "cuda"); });
    EXPECT_NE(msg.find("no CUDA device"), std::string::npos) << msg;
  }
  for (const char* bad : {"gpu", "cuda:", "cuda:x", "CPU", "cuda:99"}) {
    const std::string msg = invalid_argument_message([&] { kse::KseNetModel(path, bad); });
    EXPECT_NE(msg.find("device"), std::string::npos) << bad << ": " << msg;
  }
}

TEST(KseNetModelTest, WrongFilesThrowInvalidArgument) {
  EXPECT_THROW(kse::KseNetModel("/nonexistent/model.pt"), kse::InvalidArgument);
  const fs::path junk = temp_dir() / "junk.pt";
  std::ofstream(junk) << "not a torchscript file";
  EXPECT_THROW(kse::KseNetModel(junk.string()), kse::InvalidArgument);
}

}  // namespace

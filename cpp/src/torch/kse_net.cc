// SPDX-License-Identifier: Apache-2.0
#include <torch/cuda.h>
#include <torch/script.h>

#include <fstream>

#include "kse/errors.h"
#include "kse/torch.h"

namespace kse {

struct KseNetModel::Impl {
  torch::jit::script::Module module;
  torch::Device device{torch::kCPU};
  int k = 0;
  int len = 0;
  std::string meta;
};

namespace {

// The device named by `name` (the spellings of kse.net.device in Python); InvalidArgument for an
// unknown name or a CUDA device libtorch does not see.
torch::Device parse_device(const std::string& name) {
  if (name == "cpu") return torch::Device(torch::kCPU);
  const bool cuda_ok = torch::cuda::is_available();
  if (name == "auto") return cuda_ok ? torch::Device(torch::kCUDA, 0) : torch::Device(torch::kCPU);
  const bool cuda_name =
      name == "cuda" || (name.rfind("cuda:", 0) == 0 && name.size() > 5 &&
                         name.find_first_not_of("0123456789", 5) == std::string::npos);
  KSE_CHECK(cuda_name, "device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got '" << name << "'");
  KSE_CHECK(cuda_ok, "device: '" << name << "' requested but libtorch sees no CUDA device");
  const int index = name == "cuda" ? 0 : std::stoi(name.substr(5));
  const int count = static_cast<int>(torch::cuda::device_count());
  KSE_CHECK(index < count,
            "device: '" << name << "' requested but libtorch sees " << count << " CUDA devices");
  return torch::Device(torch::kCUDA, static_cast<torch::DeviceIndex>(index));
}

}  // namespace

KseNetModel::KseNetModel(const std::string& path, const std::string& device)
    : impl_(std::make_unique<Impl>()) {
  impl_->device = parse_device(device);
  {
    std::ifstream f(path, std::ios::binary);
    KSE_CHECK(f.good(), "model file not found or unreadable: " << path);
  }
  torch::jit::ExtraFilesMap extra{{"kse_meta.json", ""}};
  try {
    impl_->module = torch::jit::load(path, impl_->device, extra);
  } catch (const std::exception& e) {
    throw InvalidArgument("model file " + path + " is not a readable TorchScript file: " +
                          std::string(e.what()).substr(0, 200));
  }
  impl_->meta = extra["kse_meta.json"];
  KSE_CHECK(!impl_->meta.empty() && impl_->meta.find("\"kse-net\"") != std::string::npos,
            "model file " << path << " is not a kse-net export (no kse_meta.json inside)");
  KSE_CHECK(impl_->module.hasattr("k") && impl_->module.hasattr("len"),
            "model file " << path << " has no k / len attributes");
  impl_->k = static_cast<int>(impl_->module.attr("k").toInt());
  impl_->len = static_cast<int>(impl_->module.attr("len").toInt());
  KSE_CHECK(impl_->k >= 1 && impl_->len >= 1, "model file " << path << ": bad k / len");
  impl_->module.eval();
}

KseNetModel::~KseNetModel() = default;
KseNetModel::KseNetModel(KseNetModel&&) noexcept = default;
KseNetModel& KseNetModel::operator=(KseNetModel&&) noexcept = default;

int KseNetModel::k() const { return impl_->k; }
int KseNetModel::len() const { return impl_->len; }
const std::string& KseNetModel::metadata_json() const { return impl_->meta; }
std::string KseNetModel::device() const { return impl_->device.str(); }

Eigen::MatrixXd KseNetModel::predict_params_batch(const float* rows, const std::uint8_t* mask,
                                                  std::int64_t batch) const {
  KSE_CHECK(batch >= 1, "batch must be >= 1, got " << batch);
  KSE_CHECK(rows != nullptr && mask != nullptr, "rows and mask must be given");
  const std::int64_t len = impl_->len;
  torch::NoGradGuard no_grad;
  // from_blob does not copy; the tensors only live during this call.
  auto x = torch::from_blob(const_cast<float*>(rows), {batch, len, kDkpmCols}, torch::kFloat32)
               .to(impl_->device);
  auto m = torch::from_blob(const_cast<std::uint8_t*>(mask), {batch, len}, torch::kUInt8)
               .to(impl_->device)
               .to(torch::kBool);
  std::vector<torch::jit::IValue> inputs{x, m};
  at::Tensor out = impl_->module.forward(inputs)
                       .toTensor()
                       .to(torch::Device(torch::kCPU))
                       .to(torch::kFloat64)
                       .contiguous();
  KSE_NUMERIC_CHECK(
      out.dim() == 3 && out.size(0) == batch && out.size(1) == impl_->k && out.size(2) == 4,
      "model output has an unexpected shape");
  Eigen::MatrixXd params(batch * impl_->k, 4);
  const double* p = out.data_ptr<double>();
  for (std::int64_t i = 0; i < batch * impl_->k; ++i) {
    for (int j = 0; j < 4; ++j) params(i, j) = p[i * 4 + j];
  }
  KSE_NUMERIC_CHECK(params.allFinite(), "model output is not finite");
  return params;
}

Eigen::MatrixXd KseNetModel::predict_params(const Dkpm& dkpm) const {
  KSE_CHECK(
      dkpm.rows.rows() == impl_->len && dkpm.mask.size() == impl_->len,
      "dkpm must have len = " << impl_->len << " rows (the model's Len), got " << dkpm.rows.rows());
  return predict_params_batch(dkpm.rows.data(), dkpm.mask.data(), 1);
}

Gmm2 KseNetModel::predict(const Dkpm& dkpm) const {
  Eigen::MatrixXd params = predict_params(dkpm);
  // Softmax weights sum to 1 in float32; renormalise in double for Gmm2's 1e-9 tolerance.
  params.col(0) /= params.col(0).sum();
  return Gmm2::from_params(params);
}

}  // namespace kse

// C++ consumer through the RAII header: creates a runtime on the shipped model and rig (or
// on a model file read into memory first, as a vehicle loads a verified blob), runs
// synthetic frames, prints depth statistics and latency.
//   usage: infer_cpp [frames] [rig] [MODEL.onnx (erpe_mlp.onnx beside it)]
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "nexo.hpp"

static std::vector<std::uint8_t> read_file(const std::string &path) {
  std::ifstream in(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

int main(int argc, char **argv) {
  int frames = argc > 1 ? std::atoi(argv[1]) : 3;
  const char *rig = argc > 2 ? argv[2] : "nuscenes";
  const char *model = argc > 3 ? argv[3] : nullptr;  // nullptr: the embedded f32 network
  char err[512];

  nexo_runtime_config cfg = nexo::default_config();
  cfg.rig = rig;
  std::vector<std::uint8_t> network, erpe_mlp;
  if (model) {
    const std::string path(model);
    network = read_file(path);
    erpe_mlp = read_file(path.substr(0, path.find_last_of('/') + 1) + "erpe_mlp.onnx");
    if (network.empty() || erpe_mlp.empty()) {
      std::fprintf(stderr, "cannot read %s or the erpe_mlp.onnx beside it\n", model);
      return 1;
    }
    nexo::set_model(cfg, network, erpe_mlp);
  }
  cfg.pool_bytes = std::size_t{256} << 20;
  cfg.warmup_frames = 1;
  nexo::Runtime rt;
  if (nexo_status s = nexo::Runtime::create(cfg, rt); !nexo::ok(s)) {
    std::fprintf(stderr, "create: %s: %s\n", nexo::status_name(s), nexo::last_error(err, sizeof err));
    return 1;
  }
  network.clear();  // the runtime keeps no reference to the bytes
  erpe_mlp.clear();
  nexo::Runtime moved = std::move(rt);  // handles are move-only
  if (rt || !moved) return 1;
  nexo_runtime_info info{};
  if (!nexo::ok(moved.info(info))) return 1;

  // All buffers reserved before the frame loop.
  std::vector<std::vector<std::uint8_t>> pixels(info.camera_count);
  std::vector<nexo_image> images(info.camera_count);
  for (std::size_t c = 0; c < info.camera_count; c++) {
    nexo_camera cam{};
    if (!nexo::ok(nexo_runtime_camera(moved.get(), c, &cam))) return 1;
    const std::uint32_t w = cam.width, h = cam.height;
    pixels[c].resize(std::size_t{w} * h * 3);
    for (std::size_t i = 0; i < pixels[c].size(); i++) pixels[c][i] = static_cast<std::uint8_t>((i * 31 + c * 7) % 200 + 20);
    images[c] = nexo_image{pixels[c].data(), w, h, std::size_t{w} * 3, NEXO_PIXEL_FORMAT_BGR8};
  }
  std::vector<float> lidar;
  for (int i = 0; i < 10000; i++) {
    float az = static_cast<float>(i) * 0.0063f, r = 4.0f + static_cast<float>(i % 50);
    lidar.insert(lidar.end(), {r * std::cos(az), r * std::sin(az), -0.5f});
  }
  std::vector<float> depth(info.output_len), conf(info.output_len);
  nexo_frame frame{images.data(), images.size(), lidar.data(), lidar.size() / 3, 3, 0};
  nexo_depth_out out{depth.data(), depth.size(), conf.data(), conf.size(), nullptr, 0};
  for (int f = 0; f < frames; f++) {
    nexo_frame_stats st{};
    if (nexo_status s = moved.infer(frame, out, &st); !nexo::ok(s)) {
      std::fprintf(stderr, "infer: %s: %s\n", nexo::status_name(s), nexo::last_error(err, sizeof err));
      return 1;
    }
    std::printf("frame %d: %.2f ms, %u anchors\n", f, static_cast<double>(st.total_ns) / 1e6, st.anchors_selected);
  }
  double sum = 0;
  for (float d : depth) sum += d;
  std::printf("mean depth %.2f m over %zu cameras\n", sum / static_cast<double>(depth.size()), info.camera_count);
  return 0;
}

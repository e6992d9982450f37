// C++ client of a running `nexo sidecar`: writes synthetic camera frames and LiDAR in
// place into shared memory, publishes them at a fixed rate, receives depth in place and
// prints the latency of every answer (capture → depth received, and transport alone).
//   usage: sidecar_client [service] [rig] [frames] [hz]
//   e.g.   nexo sidecar --rig nuscenes &   sidecar_client nexo/nuscenes nuscenes 20 10
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <ctime>

#include "nexo.hpp"

namespace {

constexpr double kPi = 3.14159265358979323846;

void sleep_until_us(std::uint64_t t_us) noexcept {
  for (;;) {
    const std::uint64_t now = nexo_clock_us();
    if (now >= t_us) return;
    const std::uint64_t d = t_us - now;
    timespec ts{static_cast<time_t>(d / 1000000), static_cast<long>((d % 1000000) * 1000)};
    nanosleep(&ts, nullptr);
  }
}

// A ground plane and a ring of walls at 12 m seen by a 32-beam LiDAR: points in the ego
// frame, 4 floats each (x, y, z, intensity).
std::size_t write_lidar(float *pts, std::size_t capacity, std::size_t stride) noexcept {
  std::size_t n = 0;
  for (int beam = 0; beam < 32 && n < capacity; beam++) {
    const double el = (-30.0 + beam * (40.0 / 31.0)) * kPi / 180.0;
    for (int az = 0; az < 1024 && n < capacity; az++) {
      const double a = az * (2.0 * kPi / 1024.0);
      const double dx = std::cos(el) * std::cos(a), dy = std::cos(el) * std::sin(a), dz = std::sin(el);
      double t = 12.0;  // the walls
      if (dz < 0.0) t = std::min(t, -1.8 / dz);  // the ground, 1.8 m below the sensor
      float *p = pts + n * stride;
      p[0] = static_cast<float>(t * dx);
      p[1] = static_cast<float>(t * dy);
      p[2] = static_cast<float>(1.8 + t * dz);
      if (stride > 3) p[3] = 0.5f;
      n++;
    }
  }
  return n;
}

}  // namespace

int main(int argc, char **argv) {
  const char *service = argc > 1 ? argv[1] : "nexo/nuscenes";
  const char *rig = argc > 2 ? argv[2] : "nuscenes";
  const int frames = argc > 3 ? std::atoi(argv[3]) : 20;
  const double hz = argc > 4 ? std::atof(argv[4]) : 10.0;
  char err[512];

  nexo_client_config cfg = nexo::Client::default_config();
  cfg.service = service;
  cfg.rig = rig;
  cfg.max_lidar_points = 40000;
  nexo::Client client;
  if (nexo_status s = nexo::Client::open(cfg, client); !nexo::ok(s)) {
    std::fprintf(stderr, "open %s: %s: %s\n", service, nexo::status_name(s), nexo::last_error(err, sizeof err));
    return 1;
  }

  const std::uint64_t period_us = static_cast<std::uint64_t>(1e6 / (hz > 0.0 ? hz : 10.0));
  std::uint64_t next = nexo_clock_us();
  int answered = 0, dropped = 0;
  for (int f = 0; f < frames; f++) {
    sleep_until_us(next);
    next += period_us;
    nexo_frame_loan loan{};
    if (nexo_status s = client.loan_frame(loan); !nexo::ok(s)) {
      std::fprintf(stderr, "loan: %s: %s\n", nexo::status_name(s), nexo::last_error(err, sizeof err));
      return 1;
    }
    // Images written in place: a moving colour gradient per camera.
    for (std::size_t c = 0; c < loan.camera_count; c++) {
      const nexo_loan_image &im = loan.images[c];
      for (std::uint32_t y = 0; y < im.height; y++) {
        std::uint8_t *row = im.data + y * im.stride;
        for (std::uint32_t x = 0; x < im.width; x++) {
          row[3 * x + 0] = static_cast<std::uint8_t>((x + 4 * f) & 0xff);
          row[3 * x + 1] = static_cast<std::uint8_t>((y * 255) / (im.height ? im.height : 1));
          row[3 * x + 2] = static_cast<std::uint8_t>(40 * c);
        }
      }
    }
    const std::size_t points = write_lidar(loan.lidar, loan.lidar_capacity, loan.lidar_stride);
    std::uint64_t seq = 0;
    if (nexo_status s = client.publish(nexo_clock_us(), points, &seq); !nexo::ok(s)) {
      std::fprintf(stderr, "publish: %s: %s\n", nexo::status_name(s), nexo::last_error(err, sizeof err));
      return 1;
    }

    // Wait for this frame's answer (a depth sample or a drop record).
    for (;;) {
      nexo_depth_view view{};
      nexo_status s = client.receive_depth(5000000, view);
      if (s == NEXO_STATUS_TIMEOUT) {
        std::fprintf(stderr, "frame %llu: no answer in 5 s\n", static_cast<unsigned long long>(seq));
        return 1;
      }
      if (!nexo::ok(s)) {
        std::fprintf(stderr, "receive: %s: %s\n", nexo::status_name(s), nexo::last_error(err, sizeof err));
        return 1;
      }
      const nexo_depth_header &h = view.header;
      const std::uint64_t now = nexo_clock_us();
      if (h.sequence < seq) {  // an answer to an earlier frame
        (void)client.release();
        continue;
      }
      if (h.status == NEXO_DEPTH_STATUS_OK && view.len > 0) {
        float lo = view.depth[0], hi = view.depth[0];
        for (std::size_t i = 1; i < view.len; i++) {
          lo = std::min(lo, view.depth[i]);
          hi = std::max(hi, view.depth[i]);
        }
        const double e2e_ms = (now - h.capture_us) / 1e3;
        const double in_us = static_cast<double>(h.received_us - h.frame_publish_us);
        const double out_us = static_cast<double>(now - h.published_us);
        std::printf("frame %3llu  depth %.2f..%.2f m  e2e %7.2f ms  inference %7.2f ms  transport in %6.1f us out %6.1f us\n",
                    static_cast<unsigned long long>(h.sequence), lo, hi, e2e_ms, h.inference_ns / 1e6, in_us, out_us);
        answered++;
      } else {
        std::printf("frame %3llu  dropped (status %u)\n", static_cast<unsigned long long>(h.sequence), h.status);
        dropped++;
      }
      (void)client.release();
      break;
    }
  }
  std::printf("%d frames: %d answered, %d dropped\n", frames, answered, dropped);
  return answered > 0 ? 0 : 1;
}

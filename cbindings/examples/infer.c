/* Loads the shipped model and rig through the C ABI, runs synthetic frames and prints
 * depth statistics per camera and latency.
 *   usage: infer [frames] [rig]      (rig: shipped name or TOML file; default nuscenes) */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nexo.h"

static void fail(const char *what, nexo_status s) {
  char msg[512];
  size_t n = 0;
  (void)nexo_last_error(msg, sizeof msg, &n);
  fprintf(stderr, "%s failed: %s: %s\n", what, nexo_status_name(s), msg);
  exit(1);
}

int main(int argc, char **argv) {
  int frames = argc > 1 ? atoi(argv[1]) : 3;
  const char *rig = argc > 2 ? argv[2] : "nuscenes";
  const char *model = argc > 3 ? argv[3] : NULL; /* NULL: the embedded f32 network */
  printf("nexo %s (ABI %u.%u.%u)\n", nexo_version(), NEXO_VERSION_MAJOR, NEXO_VERSION_MINOR, NEXO_VERSION_PATCH);

  nexo_runtime_config cfg;
  nexo_status s = nexo_runtime_config_init(&cfg);
  if (s != NEXO_STATUS_OK) fail("nexo_runtime_config_init", s);
  cfg.rig = rig;
  cfg.model_path = model;
  cfg.pool_bytes = (size_t)256 << 20;
  cfg.warmup_frames = 1;
  nexo_runtime *rt = NULL;
  s = nexo_runtime_new(&cfg, &rt);
  if (s != NEXO_STATUS_OK) fail("nexo_runtime_new", s);

  nexo_runtime_info info;
  s = nexo_runtime_get_info(rt, &info);
  if (s != NEXO_STATUS_OK) fail("nexo_runtime_info", s);
  printf("%zu cameras, network %ux%u, %u anchors per camera\n", info.camera_count, info.input_width,
         info.input_height, info.anchors_per_camera);

  /* Native image size of each camera, from the calibration in use. */
  size_t cams = info.camera_count;
  nexo_image *images = calloc(cams, sizeof *images);
  uint8_t **pixels = calloc(cams, sizeof *pixels);
  for (size_t c = 0; c < cams; c++) {
    nexo_camera cam;
    s = nexo_runtime_camera(rt, c, &cam);
    if (s != NEXO_STATUS_OK) fail("nexo_runtime_camera", s);
    uint32_t w = cam.width, h = cam.height;
    static const char *models[] = {"pinhole", "plumb_bob", "rational_polynomial", "equidistant"};
    printf("  %s %ux%u, %s lens, depth as %s\n", cam.name, w, h,
           cam.distortion_model < 4 ? models[cam.distortion_model] : "?",
           cam.distortion_model == NEXO_DISTORTION_MODEL_EQUIDISTANT ? "range" : "z");
    pixels[c] = malloc((size_t)w * h * 3);
    for (uint32_t y = 0; y < h; y++)
      for (uint32_t x = 0; x < w; x++) {
        uint8_t *p = pixels[c] + ((size_t)y * w + x) * 3;
        int sky = y < h / 2;
        p[0] = (uint8_t)(sky ? 140 : 60 + (x * 7 + c * 13) % 50);
        p[1] = (uint8_t)(sky ? 170 : 60 + (y * 5) % 40);
        p[2] = (uint8_t)(sky ? 220 : 65);
      }
    images[c] = (nexo_image){pixels[c], w, h, (size_t)w * 3, NEXO_PIXEL_FORMAT_RGB8};
  }
  /* A ring of LiDAR points on the ground around the car, 5 to 40 m. */
  size_t points = 20000;
  float *lidar = malloc(points * 4 * sizeof *lidar);
  for (size_t i = 0; i < points; i++) {
    float az = (float)i * 6.2831853f / 997.0f, r = 5.0f + (float)(i % 36);
    lidar[i * 4 + 0] = r * cosf(az);
    lidar[i * 4 + 1] = r * sinf(az);
    lidar[i * 4 + 2] = 0.0f;
    lidar[i * 4 + 3] = 100.0f;
  }
  float *depth = malloc(info.output_len * sizeof *depth);
  float *conf = malloc(info.output_len * sizeof *conf);
  nexo_frame frame = {images, cams, lidar, points, 4, 0};
  nexo_depth_out out = {depth, info.output_len, conf, info.output_len, NULL, 0};
  for (int f = 0; f < frames; f++) {
    nexo_frame_stats st;
    frame.timestamp_us = (uint64_t)f * 100000u;
    s = nexo_runtime_infer(rt, &frame, &out, &st);
    if (s != NEXO_STATUS_OK) fail("nexo_runtime_infer", s);
    printf("frame %d: %.2f ms (inference %.2f ms), %u anchors, %llu nexo allocations\n", f, st.total_ns / 1e6,
           st.inference_ns / 1e6, st.anchors_selected, (unsigned long long)st.allocations_nexo);
  }
  size_t plane = (size_t)info.input_width * info.input_height;
  for (size_t c = 0; c < cams; c++) {
    double lo = 1e30, hi = 0, sum = 0;
    for (size_t i = 0; i < plane; i++) {
      double d = depth[c * plane + i];
      lo = d < lo ? d : lo;
      hi = d > hi ? d : hi;
      sum += d;
    }
    printf("camera %zu: depth min %.2f m, mean %.2f m, max %.2f m\n", c, lo, sum / (double)plane, hi);
  }
  nexo_runtime_free(rt);
  for (size_t c = 0; c < cams; c++) free(pixels[c]);
  free(pixels);
  free(images);
  free(lidar);
  free(depth);
  free(conf);
  return 0;
}

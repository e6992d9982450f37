/* Bad input through the C ABI: every status is checked, outputs stay untouched on
 * failure, and the runtime keeps working afterwards.
 *   usage: bad_input MODEL.onnx ERPE_MLP.onnx RIG.toml   (the rig: 2 cameras, any size) */
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nexo.h"

static int failures = 0, checks = 0;

#define EXPECT(call, want)                                                                     \
  do {                                                                                         \
    nexo_status got_ = (call);                                                                 \
    checks++;                                                                                  \
    if (got_ != (want)) {                                                                      \
      char m_[256];                                                                            \
      (void)nexo_last_error(m_, sizeof m_, NULL);                                              \
      fprintf(stderr, "FAIL line %d: %s -> %s, expected %s (%s)\n", __LINE__, #call,           \
              nexo_status_name(got_), nexo_status_name(want), m_);                             \
      failures++;                                                                              \
    }                                                                                          \
  } while (0)

#define CHECK(cond)                                                                            \
  do {                                                                                         \
    checks++;                                                                                  \
    if (!(cond)) {                                                                             \
      fprintf(stderr, "FAIL line %d: %s\n", __LINE__, #cond);                                  \
      failures++;                                                                              \
    }                                                                                          \
  } while (0)

/* The whole file in a malloc'ed buffer (NULL if it cannot be read). */
static uint8_t *read_file(const char *path, size_t *len) {
  FILE *f = fopen(path, "rb");
  if (!f) return NULL;
  uint8_t *buf = NULL;
  if (fseek(f, 0, SEEK_END) == 0) {
    long n = ftell(f);
    if (n > 0 && fseek(f, 0, SEEK_SET) == 0 && (buf = malloc((size_t)n)) != NULL) {
      if (fread(buf, 1, (size_t)n, f) == (size_t)n) {
        *len = (size_t)n;
      } else {
        free(buf);
        buf = NULL;
      }
    }
  }
  fclose(f);
  return buf;
}

static nexo_runtime_config base_config(const char *rig) {
  nexo_runtime_config c;
  (void)nexo_runtime_config_init(&c);
  c.rig = rig;
  c.pool_bytes = (size_t)128 << 20;
  c.warmup_frames = 1;
  c.native_output = 0;
  return c;
}

int main(int argc, char **argv) {
  if (argc < 4) {
    fprintf(stderr, "usage: %s MODEL.onnx ERPE_MLP.onnx RIG.toml [STREAMING_MODEL.onnx]\n", argv[0]);
    return 2;
  }
  const char *model = argv[1], *mlp = argv[2], *rig = argv[3];
  nexo_runtime *rt = NULL, *sentinel = (nexo_runtime *)(uintptr_t)0x1;

  /* Version and error plumbing. */
  CHECK(strlen(nexo_version()) >= 5);
  CHECK(NEXO_VERSION_NUMBER == ((NEXO_VERSION_MAJOR << 16) | (NEXO_VERSION_MINOR << 8) | NEXO_VERSION_PATCH));
  CHECK(strcmp(nexo_status_name(NEXO_STATUS_SHAPE), "NEXO_STATUS_SHAPE") == 0);
  CHECK(strcmp(nexo_status_name(9999), "NEXO_STATUS_UNKNOWN") == 0);
  EXPECT(nexo_runtime_config_init(NULL), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_last_error(NULL, 0, NULL), NEXO_STATUS_OK);
  EXPECT(nexo_last_error(NULL, 5, NULL), NEXO_STATUS_NULL_PARAMETER);
  nexo_runtime_free(NULL);

  /* Creation. */
  nexo_runtime_config cfg = base_config(rig);
  EXPECT(nexo_runtime_new(NULL, &rt), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_runtime_new(&cfg, NULL), NEXO_STATUS_NULL_PARAMETER);
  {
    char tiny[8];
    size_t n = 0;
    EXPECT(nexo_last_error(tiny, sizeof tiny, &n), NEXO_STATUS_OK);
    CHECK(n == 7 && tiny[7] == '\0'); /* "out is NULL" truncated to fit */
  }
  nexo_runtime_config c = cfg;
  c.struct_size = 0;
  rt = sentinel;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  CHECK(rt == sentinel); /* outputs written only on success */
  c = cfg;
  c.rig = NULL;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_NULL_PARAMETER);
  c = cfg;
  c.rig = "/no/such/rig.toml";
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_CALIBRATION);
  c = cfg;
  c.threads = 0;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  c.threads = 100000; /* more threads than cores */
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  c = cfg;
  c.pin_core = 4095; /* not a core of this machine */
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  c.pin_core = -7;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  {
    const uint32_t cores[2] = {0, 0};
    c = cfg;
    c.pin_core_count = 1; /* a count without a list */
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_NULL_PARAMETER);
    c.pin_cores = cores;
    c.pin_core = 0; /* both forms */
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
    c.pin_core = -1;
    c.pin_core_count = 2; /* more cores than threads (1) */
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  }
  c = cfg;
  c.precision = 77;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  c = cfg;
  c.model_path = "/no/such/model.onnx";
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
  {
    /* A truncated copy of the model. */
    FILE *in = fopen(model, "rb"), *out = fopen("/tmp/nexo_truncated.onnx", "wb");
    CHECK(in && out);
    if (in && out) {
      char buf[4096];
      size_t n = fread(buf, 1, sizeof buf, in);
      fwrite(buf, 1, n, out);
    }
    if (in) fclose(in);
    if (out) fclose(out);
    c = cfg;
    c.model_path = "/tmp/nexo_truncated.onnx";
    c.erpe_mlp_path = mlp;
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
    remove("/tmp/nexo_truncated.onnx");
  }
  CHECK(rt == sentinel);

  /* Models from memory: NULL with a length, zero length, truncated bytes, bytes that are
   * not ONNX, and ambiguous combinations; each refused, `rt` untouched. */
  {
    size_t model_len = 0, mlp_len = 0;
    uint8_t *model_bytes = read_file(model, &model_len), *mlp_bytes = read_file(mlp, &mlp_len);
    CHECK(model_bytes && mlp_bytes && model_len > 4096);
    static const uint8_t not_onnx[] = "this is not an ONNX model";
    c = cfg;
    c.model_len = 100;
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
    c = cfg;
    c.model_data = not_onnx;
    c.model_len = 0;
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
    c.model_len = sizeof not_onnx;
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
    c.model_data = model_bytes;
    c.model_len = 4096; /* truncated */
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
    c.model_len = model_len;
    c.erpe_mlp_data = mlp_bytes;
    c.erpe_mlp_len = mlp_len / 2; /* truncated ERPE MLP */
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
    c.erpe_mlp_data = NULL;
    c.erpe_mlp_len = 7;
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_MODEL);
    c.erpe_mlp_len = 0;
    c.model_path = model; /* both a path and bytes */
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
    c = cfg;
    c.erpe_mlp_path = mlp; /* an ERPE MLP without a network */
    EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
    CHECK(rt == sentinel);

    /* The same model from memory and from files gives the same depth; the bytes may be
     * freed once the runtime exists. A caller built before the model_data fields existed
     * (a smaller struct_size) still gets the file model. */
    nexo_runtime *from_memory = NULL, *from_files = NULL, *old_caller = NULL;
    c = cfg;
    c.model_data = model_bytes;
    c.model_len = model_len;
    c.erpe_mlp_data = mlp_bytes;
    c.erpe_mlp_len = mlp_len;
    EXPECT(nexo_runtime_new(&c, &from_memory), NEXO_STATUS_OK);
    free(model_bytes);
    free(mlp_bytes);
    c = cfg;
    c.model_path = model;
    c.erpe_mlp_path = mlp;
    EXPECT(nexo_runtime_new(&c, &from_files), NEXO_STATUS_OK);
    c.struct_size = offsetof(nexo_runtime_config, model_data);
    c.model_data = not_onnx; /* past the caller's struct: never read */
    c.model_len = sizeof not_onnx;
    EXPECT(nexo_runtime_new(&c, &old_caller), NEXO_STATUS_OK);
    if (from_memory && from_files && old_caller) {
      nexo_runtime_info mi;
      EXPECT(nexo_runtime_get_info(from_memory, &mi), NEXO_STATUS_OK);
      size_t cw = 0, ch = 0;
      nexo_camera cam;
      EXPECT(nexo_runtime_camera(from_memory, 0, &cam), NEXO_STATUS_OK);
      cw = cam.width;
      ch = cam.height;
      uint8_t *pix = calloc(cw * ch * 3, 1);
      float *d1 = calloc(mi.output_len, sizeof(float)), *d2 = calloc(mi.output_len, sizeof(float));
      float *d3 = calloc(mi.output_len, sizeof(float));
      nexo_image im[NEXO_MAX_CAMERAS];
      for (size_t i = 0; i < mi.camera_count; i++) {
        nexo_image one = {pix, (uint32_t)cw, (uint32_t)ch, cw * 3, NEXO_PIXEL_FORMAT_RGB8};
        im[i] = one;
      }
      float pts[6] = {6.0f, 0.5f, 0.3f, 9.0f, -1.0f, 0.1f};
      nexo_frame fr = {im, mi.camera_count, pts, 2, 3, 1};
      nexo_depth_out o1 = {d1, mi.output_len, NULL, 0, NULL, 0};
      nexo_depth_out o2 = {d2, mi.output_len, NULL, 0, NULL, 0};
      nexo_depth_out o3 = {d3, mi.output_len, NULL, 0, NULL, 0};
      EXPECT(nexo_runtime_infer(from_memory, &fr, &o1, NULL), NEXO_STATUS_OK);
      EXPECT(nexo_runtime_infer(from_files, &fr, &o2, NULL), NEXO_STATUS_OK);
      EXPECT(nexo_runtime_infer(old_caller, &fr, &o3, NULL), NEXO_STATUS_OK);
      CHECK(memcmp(d1, d2, mi.output_len * sizeof(float)) == 0);
      CHECK(memcmp(d1, d3, mi.output_len * sizeof(float)) == 0);
      free(pix);
      free(d1);
      free(d2);
      free(d3);
    }
    nexo_runtime_free(from_memory);
    nexo_runtime_free(from_files);
    nexo_runtime_free(old_caller);
  }

  /* Cameras as structs: NaN intrinsics, a non-unit quaternion, zero size. */
  nexo_camera cams[2];
  memset(cams, 0, sizeof cams);
  for (int i = 0; i < 2; i++) {
    snprintf(cams[i].name, sizeof cams[i].name, "CAM_%d", i);
    cams[i].width = 200;
    cams[i].height = 100;
    cams[i].fx = cams[i].fy = 150.0;
    cams[i].cx = 99.5;
    cams[i].cy = 49.5;
    /* Optical axis forward (i = 0) or left (i = 1). */
    double s = sqrt(0.5);
    double qa[4] = {0.5, -0.5, 0.5, -0.5}, qb[4] = {0.0, 0.0, s, -s};
    memcpy(cams[i].rotation, i == 0 ? qa : qb, sizeof qa);
    cams[i].translation[0] = 1.5;
    cams[i].translation[2] = 1.6;
  }
  c = cfg;
  c.cameras = cams;
  c.camera_count = 2;
  cams[1].fx = NAN;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_CALIBRATION);
  cams[1].fx = 150.0;
  cams[0].rotation[0] = 2.0;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_CALIBRATION);
  cams[0].rotation[0] = 0.5;
  cams[0].width = 0;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_CALIBRATION);
  cams[0].width = 200;
  c.camera_count = 0;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_INVALID_ARGUMENT);
  c.camera_count = 2;
  memcpy(cams[1].name, cams[0].name, sizeof cams[0].name);
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_CALIBRATION);
  snprintf(cams[1].name, sizeof cams[1].name, "CAM_1");

  /* A good runtime from the camera structs. */
  rt = NULL;
  EXPECT(nexo_runtime_new(&c, &rt), NEXO_STATUS_OK);
  if (!rt) {
    fprintf(stderr, "cannot continue without a runtime\n");
    return 1;
  }
  nexo_runtime_info info;
  EXPECT(nexo_runtime_get_info(rt, &info), NEXO_STATUS_OK);
  EXPECT(nexo_runtime_get_info(NULL, &info), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_runtime_get_info(rt, NULL), NEXO_STATUS_NULL_PARAMETER);
  CHECK(info.camera_count == 2 && info.output_len == 2 * (size_t)info.input_width * info.input_height);
  nexo_camera back;
  EXPECT(nexo_runtime_camera(rt, 1, &back), NEXO_STATUS_OK);
  CHECK(strcmp(back.name, "CAM_1") == 0 && back.width == 200);
  EXPECT(nexo_runtime_camera(rt, 2, &back), NEXO_STATUS_INVALID_ARGUMENT);

  size_t px = 200 * 100 * 3;
  uint8_t *img = malloc(px);
  for (size_t i = 0; i < px; i++) img[i] = (uint8_t)(i * 7 % 251);
  nexo_image images[2] = {{img, 200, 100, 600, NEXO_PIXEL_FORMAT_RGB8}, {img, 200, 100, 600, NEXO_PIXEL_FORMAT_BGR8}};
  float lidar[3 * 64];
  for (int i = 0; i < 64; i++) {
    lidar[3 * i] = 4.0f + (float)(i % 8);
    lidar[3 * i + 1] = -3.0f + 0.1f * (float)i;
    lidar[3 * i + 2] = 0.2f;
  }
  float *depth = malloc(info.output_len * sizeof(float));
  float *first = malloc(info.output_len * sizeof(float));
  float *conf = malloc(info.output_len * sizeof(float));
  nexo_frame frame = {images, 2, lidar, 64, 3, 1};
  nexo_depth_out out = {depth, info.output_len, conf, info.output_len, NULL, 0};
  nexo_frame_stats st;
  EXPECT(nexo_runtime_infer(rt, &frame, &out, &st), NEXO_STATUS_OK);
  CHECK(st.allocations_nexo == 0);
  memcpy(first, depth, info.output_len * sizeof(float));

  /* Bad frames: each refused, the output buffer left as it was. */
  for (size_t i = 0; i < info.output_len; i++) depth[i] = -7.0f;
  nexo_frame f;
  nexo_depth_out o;
  nexo_image bad[2];
  EXPECT(nexo_runtime_infer(NULL, &frame, &out, NULL), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_runtime_infer(rt, NULL, &out, NULL), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_runtime_infer(rt, &frame, NULL, NULL), NEXO_STATUS_NULL_PARAMETER);
  f = frame;
  f.images = NULL;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_NULL_PARAMETER);
  f = frame;
  f.image_count = 1;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_SHAPE);
  f.image_count = 1000;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_SHAPE);
  memcpy(bad, images, sizeof bad);
  f = frame;
  f.images = bad;
  bad[1].data = NULL;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_NULL_PARAMETER);
  memcpy(bad, images, sizeof bad);
  bad[1].width = 199;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_SHAPE);
  memcpy(bad, images, sizeof bad);
  bad[0].width = 0;
  bad[0].height = 0;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_SHAPE);
  memcpy(bad, images, sizeof bad);
  bad[0].stride = 599;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_SHAPE);
  memcpy(bad, images, sizeof bad);
  bad[0].format = 5;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_INVALID_ARGUMENT);
  memcpy(bad, images, sizeof bad);
  bad[0].stride = (size_t)-1;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_INVALID_ARGUMENT);
  f = frame;
  f.lidar = NULL;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_NULL_PARAMETER);
  f = frame;
  f.lidar_stride = 2;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_SHAPE);
  f = frame;
  f.lidar_count = (size_t)-1 / 2;
  EXPECT(nexo_runtime_infer(rt, &f, &out, NULL), NEXO_STATUS_INVALID_ARGUMENT);
  o = out;
  o.depth = NULL;
  EXPECT(nexo_runtime_infer(rt, &frame, &o, NULL), NEXO_STATUS_NULL_PARAMETER);
  o = out;
  o.depth_capacity = info.output_len - 1;
  EXPECT(nexo_runtime_infer(rt, &frame, &o, NULL), NEXO_STATUS_CAPACITY);
  o = out;
  o.confidence_capacity = 0;
  EXPECT(nexo_runtime_infer(rt, &frame, &o, NULL), NEXO_STATUS_CAPACITY);
  o = out;
  o.native_depth = depth;
  o.native_capacity = 10;
  EXPECT(nexo_runtime_infer(rt, &frame, &o, NULL), NEXO_STATUS_INVALID_ARGUMENT); /* not prepared */
  int untouched = 1;
  for (size_t i = 0; i < info.output_len; i++) untouched &= depth[i] == -7.0f;
  CHECK(untouched);

  /* All-NaN and empty LiDAR are frames, not errors. */
  float nan_lidar[3 * 16];
  for (int i = 0; i < 48; i++) nan_lidar[i] = NAN;
  f = frame;
  f.lidar = nan_lidar;
  f.lidar_count = 16;
  EXPECT(nexo_runtime_infer(rt, &f, &out, &st), NEXO_STATUS_OK);
  CHECK(st.lidar_nonfinite == 16 && st.anchors_selected == 0);
  f.lidar = NULL;
  f.lidar_count = 0;
  EXPECT(nexo_runtime_infer(rt, &f, &out, &st), NEXO_STATUS_OK);

  /* A missing camera: data NULL and a zero size. The frame goes on; that camera's depth is
     NaN with confidence 0 and its status NEXO_CAMERA_STATUS_MISSING. */
  memcpy(bad, images, sizeof bad);
  f = frame;
  f.images = bad;
  bad[1].data = NULL;
  bad[1].width = 0;
  bad[1].height = 0;
  bad[1].stride = 0;
  EXPECT(nexo_runtime_infer(rt, &f, &out, &st), NEXO_STATUS_OK);
  {
    uint32_t cs[4] = {9, 9, 9, 9};
    size_t ncs = 0;
    EXPECT(nexo_runtime_camera_status(rt, cs, 4, &ncs), NEXO_STATUS_OK);
    CHECK(ncs == 2 && cs[0] == NEXO_CAMERA_STATUS_OK && cs[1] == NEXO_CAMERA_STATUS_MISSING && cs[2] == 9);
    size_t plane = info.output_len / 2;
    int masked = 1, kept = 1;
    for (size_t i = 0; i < plane; i++) kept &= isfinite(depth[i]) && depth[i] > 0.0f;
    for (size_t i = plane; i < 2 * plane; i++) masked &= isnan(depth[i]) && conf[i] == 0.0f;
    CHECK(kept && masked);
    EXPECT(nexo_runtime_camera_status(rt, cs, 1, NULL), NEXO_STATUS_CAPACITY);
    EXPECT(nexo_runtime_camera_status(NULL, cs, 4, NULL), NEXO_STATUS_NULL_PARAMETER);
    EXPECT(nexo_runtime_camera_status(rt, NULL, 4, NULL), NEXO_STATUS_NULL_PARAMETER);
  }
  /* Every camera missing: its own status, nothing written. */
  bad[0] = bad[1];
  for (size_t i = 0; i < info.output_len; i++) depth[i] = -7.0f;
  EXPECT(nexo_runtime_infer(rt, &f, &out, &st), NEXO_STATUS_NO_CAMERAS);
  untouched = 1;
  for (size_t i = 0; i < info.output_len; i++) untouched &= depth[i] == -7.0f;
  CHECK(untouched);
  CHECK(strcmp(nexo_status_name(NEXO_STATUS_NO_CAMERAS), "NEXO_STATUS_NO_CAMERAS") == 0);

  /* Calibration changes. */
  EXPECT(nexo_runtime_set_calibration(NULL, cams, 2), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_runtime_set_calibration(rt, NULL, 2), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_runtime_set_calibration(rt, cams, 1), NEXO_STATUS_SHAPE); /* other camera count */
  cams[0].cx = NAN;
  EXPECT(nexo_runtime_set_calibration(rt, cams, 2), NEXO_STATUS_CALIBRATION);
  cams[0].cx = 99.5;
  cams[0].rotation[1] = 0.9; /* not a unit quaternion */
  EXPECT(nexo_runtime_set_calibration(rt, cams, 2), NEXO_STATUS_CALIBRATION);
  cams[0].rotation[1] = -0.5;
  EXPECT(nexo_runtime_set_calibration_file(rt, "/no/such.toml"), NEXO_STATUS_CALIBRATION);
  EXPECT(nexo_runtime_set_calibration_file(rt, NULL), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_runtime_get_info(rt, &info), NEXO_STATUS_OK);
  CHECK(info.calibration_generation == 1);

  /* After all of that, the same frame gives the same depth as the first time. */
  EXPECT(nexo_runtime_infer(rt, &frame, &out, &st), NEXO_STATUS_OK);
  CHECK(memcmp(depth, first, info.output_len * sizeof(float)) == 0);
  CHECK(st.allocations_nexo == 0 && st.allocations_system == 0);
  /* A valid new calibration is applied. */
  EXPECT(nexo_runtime_set_calibration(rt, cams, 2), NEXO_STATUS_OK);
  EXPECT(nexo_runtime_get_info(rt, &info), NEXO_STATUS_OK);
  CHECK(info.calibration_generation == 2);

  uint32_t single = 99;
  EXPECT(nexo_runtime_stream_status(rt, &single, NULL, NULL, NULL), NEXO_STATUS_OK);
  CHECK(single == NEXO_STREAM_STATUS_NOT_STREAMING);
  nexo_runtime_free(rt);

  /* Frozen cameras, configured from C: after frozen_after identical images a camera is
     reported FROZEN; with mask_frozen it is masked like a missing one (here both cameras
     are, so the frame has none left). */
  for (int mask = 0; mask <= 1; mask++) {
    nexo_runtime *fr = NULL;
    nexo_runtime_config fc = c;
    fc.frozen_after = 2;
    fc.mask_frozen = (uint32_t)mask;
    EXPECT(nexo_runtime_new(&fc, &fr), NEXO_STATUS_OK);
    if (!fr) break;
    nexo_status last = NEXO_STATUS_OK;
    for (int k = 0; k < 4; k++) last = nexo_runtime_infer(fr, &frame, &out, &st);
    uint32_t cs[2] = {9, 9};
    size_t ncs = 0;
    EXPECT(nexo_runtime_camera_status(fr, cs, 2, &ncs), NEXO_STATUS_OK);
    if (mask) {
      EXPECT(last, NEXO_STATUS_NO_CAMERAS);
      CHECK(cs[0] == NEXO_CAMERA_STATUS_FROZEN_MASKED && cs[1] == NEXO_CAMERA_STATUS_FROZEN_MASKED);
    } else {
      EXPECT(last, NEXO_STATUS_OK);
      CHECK(cs[0] == NEXO_CAMERA_STATUS_FROZEN && cs[1] == NEXO_CAMERA_STATUS_FROZEN);
    }
    nexo_runtime_free(fr);
  }
  /* A single-frame network has no stream; the stream calls check their handle. */
  uint32_t ss = 99;
  EXPECT(nexo_runtime_stream_status(NULL, &ss, NULL, NULL, NULL), NEXO_STATUS_NULL_PARAMETER);
  CHECK(ss == 99);
  EXPECT(nexo_runtime_reset_stream(NULL), NEXO_STATUS_NULL_PARAMETER);
  EXPECT(nexo_frame_ext_init(NULL), NEXO_STATUS_NULL_PARAMETER);

  /* The streaming network: a pose per frame through nexo_frame_ext. */
  if (argc > 4) {
    nexo_runtime_config sc = c;
    sc.model_path = argv[4];
    sc.erpe_mlp_path = NULL; /* erpe_mlp.onnx beside it */
    nexo_runtime *srt = NULL;
    EXPECT(nexo_runtime_new(&sc, &srt), NEXO_STATUS_OK);
    if (srt) {
      nexo_runtime_info si;
      EXPECT(nexo_runtime_get_info(srt, &si), NEXO_STATUS_OK);
      float *sd = malloc(si.output_len * sizeof(float));
      nexo_depth_out so = {sd, si.output_len, NULL, 0, NULL, 0};
      double pose[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
      nexo_frame_ext ext;
      EXPECT(nexo_frame_ext_init(&ext), NEXO_STATUS_OK);
      CHECK(ext.struct_size == sizeof ext && ext.world_to_ego == NULL);
      ext.world_to_ego = pose;
      nexo_frame sf = frame;
      uint64_t past = 0, resets = 0;
      size_t bytes = 0;
      sf.timestamp_us = 1000000;
      EXPECT(nexo_runtime_infer_ext(srt, &sf, &ext, &so, NULL), NEXO_STATUS_OK);
      EXPECT(nexo_runtime_stream_status(srt, &ss, NULL, NULL, &bytes), NEXO_STATUS_OK);
      CHECK(ss == NEXO_STREAM_STATUS_FIRST && bytes > 0);
      /* The past's memory counts the one past LiDAR sweep kept by default: 65,536 points
         of 24 bytes, more than this network's cached tokens. */
      CHECK(bytes > (size_t)65536 * 24);
      sf.timestamp_us += 100000;
      pose[3] = -1.0; /* one metre further along x */
      EXPECT(nexo_runtime_infer_ext(srt, &sf, &ext, &so, NULL), NEXO_STATUS_OK);
      EXPECT(nexo_runtime_stream_status(srt, &ss, &past, &resets, NULL), NEXO_STATUS_OK);
      CHECK(ss == NEXO_STREAM_STATUS_PAST && past == 1 && resets == 1);
      /* The old entry point: no pose, a reset frame. */
      sf.timestamp_us += 100000;
      EXPECT(nexo_runtime_infer(srt, &sf, &so, NULL), NEXO_STATUS_OK);
      EXPECT(nexo_runtime_stream_status(srt, &ss, NULL, NULL, NULL), NEXO_STATUS_OK);
      CHECK(ss == NEXO_STREAM_STATUS_NO_POSE);
      /* A pose that is not rigid is not an error: a reset frame, said so. */
      pose[0] = 2.0;
      sf.timestamp_us += 100000;
      EXPECT(nexo_runtime_infer_ext(srt, &sf, &ext, &so, NULL), NEXO_STATUS_OK);
      EXPECT(nexo_runtime_stream_status(srt, &ss, NULL, NULL, NULL), NEXO_STATUS_OK);
      CHECK(ss == NEXO_STREAM_STATUS_BAD_POSE);
      pose[0] = 1.0;
      EXPECT(nexo_runtime_reset_stream(srt), NEXO_STATUS_OK);
      sf.timestamp_us += 100000;
      EXPECT(nexo_runtime_infer_ext(srt, &sf, &ext, &so, NULL), NEXO_STATUS_OK);
      EXPECT(nexo_runtime_stream_status(srt, &ss, NULL, NULL, NULL), NEXO_STATUS_OK);
      CHECK(ss == NEXO_STREAM_STATUS_REQUESTED);
      /* An extension without its struct_size is refused and changes nothing. */
      nexo_frame_ext bad = ext;
      bad.struct_size = 0;
      sd[0] = 12345.0f;
      sf.timestamp_us += 100000;
      EXPECT(nexo_runtime_infer_ext(srt, &sf, &bad, &so, NULL), NEXO_STATUS_INVALID_ARGUMENT);
      CHECK(sd[0] == 12345.0f);
      free(sd);
      nexo_runtime_free(srt);
      /* Temporal fusion off from C: every frame a reset frame. */
      CHECK(sc.temporal == 1);
      sc.temporal = 0;
      srt = NULL;
      EXPECT(nexo_runtime_new(&sc, &srt), NEXO_STATUS_OK);
      if (srt) {
        float *sd2 = malloc(si.output_len * sizeof(float));
        nexo_depth_out so2 = {sd2, si.output_len, NULL, 0, NULL, 0};
        for (int k = 0; k < 2; k++) {
          sf.timestamp_us += 100000;
          EXPECT(nexo_runtime_infer_ext(srt, &sf, &ext, &so2, NULL), NEXO_STATUS_OK);
          EXPECT(nexo_runtime_stream_status(srt, &ss, NULL, NULL, NULL), NEXO_STATUS_OK);
          CHECK(ss == NEXO_STREAM_STATUS_DISABLED);
        }
        free(sd2);
        nexo_runtime_free(srt);
      }
      /* Past sweeps: one by default, at most eight; more is refused and writes nothing. */
      sc.temporal = 1;
      CHECK(sc.past_sweeps == 1);
      sc.past_sweeps = 9;
      srt = NULL;
      EXPECT(nexo_runtime_new(&sc, &srt), NEXO_STATUS_INVALID_ARGUMENT);
      CHECK(srt == NULL);
    }
  }
  free(img);
  free(depth);
  free(first);
  free(conf);
  (void)model;
  printf("bad_input: %d checks, %d failures\n", checks, failures);
  return failures == 0 ? 0 : 1;
}

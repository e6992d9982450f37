// nexo.hpp — C++17 RAII wrapper over the C ABI in nexo.h (hand-written).
//
// Move-only handles owning a nexo_runtime through std::unique_ptr with a deleter; every
// call is noexcept and returns a [[nodiscard]] nexo_status; no exceptions and no
// std::string on the frame path. Error text is copied into a caller buffer.
#ifndef NEXO_HPP
#define NEXO_HPP

#include <cstddef>
#include <cstdint>
#include <iterator>
#include <memory>
#include <type_traits>
#include <utility>

#include "nexo.h"

namespace nexo {

/// Whether a status is NEXO_STATUS_OK.
[[nodiscard]] inline bool ok(nexo_status s) noexcept { return s == NEXO_STATUS_OK; }

/// Static name of a status ("NEXO_STATUS_SHAPE").
[[nodiscard]] inline const char *status_name(nexo_status s) noexcept { return nexo_status_name(s); }

/// Copies the calling thread's last error into `buf` (NUL-terminated, truncated); returns
/// `buf`.
inline const char *last_error(char *buf, std::size_t len) noexcept {
  std::size_t written = 0;
  if (nexo_last_error(buf, len, &written) != NEXO_STATUS_OK && len > 0) buf[0] = '\0';
  return buf;
}

/// A runtime configuration with the library defaults.
[[nodiscard]] inline nexo_runtime_config default_config() noexcept {
  nexo_runtime_config c{};
  (void)nexo_runtime_config_init(&c);
  return c;
}

/// A read-only view of bytes (what std::span<const std::uint8_t> is in C++20), e.g. a model
/// blob whose signature the caller has checked.
class ByteView {
 public:
  constexpr ByteView() noexcept = default;
  constexpr ByteView(const std::uint8_t *data, std::size_t size) noexcept : data_(data), size_(size) {}
  /// Any contiguous container of bytes (std::vector<std::uint8_t>, std::array, std::string…).
  template <class C, class = decltype(std::data(std::declval<const C &>())),
            class = std::enable_if_t<sizeof(*std::data(std::declval<const C &>())) == 1>>
  ByteView(const C &c) noexcept  // NOLINT(google-explicit-constructor): a view, like span
      : data_(reinterpret_cast<const std::uint8_t *>(std::data(c))), size_(std::size(c)) {}

  [[nodiscard]] constexpr const std::uint8_t *data() const noexcept { return data_; }
  [[nodiscard]] constexpr std::size_t size() const noexcept { return size_; }
  [[nodiscard]] constexpr bool empty() const noexcept { return size_ == 0; }

 private:
  const std::uint8_t *data_ = nullptr;
  std::size_t size_ = 0;
};

/// Makes `config` load the network (and the ERPE MLP, or the embedded one when `erpe_mlp` is
/// empty) from memory instead of files. The bytes are read during Runtime::create only.
inline void set_model(nexo_runtime_config &config, ByteView network, ByteView erpe_mlp = {}) noexcept {
  config.model_path = nullptr;
  config.model_data = network.data();
  config.model_len = network.size();
  config.erpe_mlp_path = nullptr;
  config.erpe_mlp_data = erpe_mlp.empty() ? nullptr : erpe_mlp.data();
  config.erpe_mlp_len = erpe_mlp.empty() ? 0 : erpe_mlp.size();
}

namespace detail {
struct RuntimeDeleter {
  void operator()(nexo_runtime *p) const noexcept { nexo_runtime_free(p); }
};
}  // namespace detail

/// Owns a nexo_runtime. Empty after a move or a failed create().
class Runtime {
 public:
  Runtime() noexcept = default;
  Runtime(Runtime &&) noexcept = default;
  Runtime &operator=(Runtime &&) noexcept = default;
  Runtime(const Runtime &) = delete;
  Runtime &operator=(const Runtime &) = delete;
  ~Runtime() = default;

  /// Creates a runtime into `out` (left unchanged on failure).
  [[nodiscard]] static nexo_status create(const nexo_runtime_config &config, Runtime &out) noexcept {
    nexo_runtime *raw = nullptr;
    nexo_status s = nexo_runtime_new(&config, &raw);
    if (s == NEXO_STATUS_OK) out.ptr_.reset(raw);
    return s;
  }

  [[nodiscard]] explicit operator bool() const noexcept { return ptr_ != nullptr; }
  [[nodiscard]] nexo_runtime *get() const noexcept { return ptr_.get(); }

  [[nodiscard]] nexo_status info(nexo_runtime_info &out) const noexcept { return nexo_runtime_get_info(ptr_.get(), &out); }

  [[nodiscard]] nexo_status infer(const nexo_frame &frame, const nexo_depth_out &out,
                                  nexo_frame_stats *stats = nullptr) noexcept {
    return nexo_runtime_infer(ptr_.get(), &frame, &out, stats);
  }

  /// Infers a frame with its ego pose (`world_to_ego`: 16 doubles, row-major, world → ego),
  /// which a streaming network needs to use the previous frame.
  [[nodiscard]] nexo_status infer(const nexo_frame &frame, const double (&world_to_ego)[16],
                                  const nexo_depth_out &out, nexo_frame_stats *stats = nullptr) noexcept {
    nexo_frame_ext ext;
    nexo_status s = nexo_frame_ext_init(&ext);
    if (s != NEXO_STATUS_OK) return s;
    ext.world_to_ego = world_to_ego;
    return nexo_runtime_infer_ext(ptr_.get(), &frame, &ext, &out, stats);
  }

  /// Forgets a streaming network's past: the next frame runs as a reset frame.
  [[nodiscard]] nexo_status reset_stream() noexcept { return nexo_runtime_reset_stream(ptr_.get()); }

  /// The nexo_stream_status of the last frame, and the frames with and without the past.
  [[nodiscard]] nexo_status stream_status(std::uint32_t &status, std::uint64_t *frames_with_past = nullptr,
                                          std::uint64_t *reset_frames = nullptr,
                                          std::size_t *past_bytes = nullptr) const noexcept {
    return nexo_runtime_stream_status(ptr_.get(), &status, frames_with_past, reset_frames, past_bytes);
  }

  /// Each camera's nexo_camera_status in the last frame (rig order); `written` receives
  /// the camera count.
  [[nodiscard]] nexo_status camera_status(std::uint32_t *status, std::size_t len,
                                          std::size_t *written = nullptr) const noexcept {
    return nexo_runtime_camera_status(ptr_.get(), status, len, written);
  }

  [[nodiscard]] nexo_status set_calibration(const nexo_camera *cameras, std::size_t count) noexcept {
    return nexo_runtime_set_calibration(ptr_.get(), cameras, count);
  }

  [[nodiscard]] nexo_status set_calibration_file(const char *rig) noexcept {
    return nexo_runtime_set_calibration_file(ptr_.get(), rig);
  }

 private:
  std::unique_ptr<nexo_runtime, detail::RuntimeDeleter> ptr_;
};

namespace detail {
struct ClientDeleter {
  void operator()(nexo_client *p) const noexcept { nexo_client_free(p); }
};
}  // namespace detail

/// A client of a running `nexo sidecar` (shared memory over iceoryx2). Move-only; one
/// thread at a time. Frames are written in place into loaned shared memory; depth is read
/// in place until release() or the next receive().
class Client {
 public:
  Client() noexcept = default;
  Client(Client &&) noexcept = default;
  Client &operator=(Client &&) noexcept = default;
  Client(const Client &) = delete;
  Client &operator=(const Client &) = delete;
  ~Client() = default;

  /// A client configuration with the library defaults.
  [[nodiscard]] static nexo_client_config default_config() noexcept {
    nexo_client_config c{};
    (void)nexo_client_config_init(&c);
    return c;
  }

  /// Opens the sidecar's services into `out` (left unchanged on failure).
  [[nodiscard]] static nexo_status open(const nexo_client_config &config, Client &out) noexcept {
    nexo_client *raw = nullptr;
    nexo_status s = nexo_client_open(&config, &raw);
    if (s == NEXO_STATUS_OK) out.ptr_.reset(raw);
    return s;
  }

  [[nodiscard]] explicit operator bool() const noexcept { return ptr_ != nullptr; }
  [[nodiscard]] nexo_client *get() const noexcept { return ptr_.get(); }

  /// Loans the next frame in shared memory; `loan` says where to write images and LiDAR.
  [[nodiscard]] nexo_status loan_frame(nexo_frame_loan &loan) noexcept { return nexo_client_loan_frame(ptr_.get(), &loan); }

  /// Marks camera `camera` of the loaned frame missing (no image this frame).
  /// The loaned frame's ego pose (16 doubles, row-major, world → ego), or clears it.
  [[nodiscard]] nexo_status set_ego_pose(const double (&world_to_ego)[16]) noexcept {
    return nexo_client_set_ego_pose(ptr_.get(), world_to_ego);
  }
  [[nodiscard]] nexo_status clear_ego_pose() noexcept { return nexo_client_set_ego_pose(ptr_.get(), nullptr); }

  [[nodiscard]] nexo_status mark_missing(std::size_t camera) noexcept {
    return nexo_client_mark_missing(ptr_.get(), camera);
  }

  /// Publishes the loaned frame.
  [[nodiscard]] nexo_status publish(std::uint64_t capture_us, std::size_t lidar_count,
                                    std::uint64_t *sequence = nullptr) noexcept {
    return nexo_client_publish(ptr_.get(), capture_us, lidar_count, sequence);
  }

  /// Receives the next depth sample or drop record; timeout_us < 0 waits forever, 0 polls.
  [[nodiscard]] nexo_status receive_depth(std::int64_t timeout_us, nexo_depth_view &view) noexcept {
    return nexo_client_receive_depth(ptr_.get(), timeout_us, &view);
  }

  /// Releases the last received sample (its pointers become invalid).
  [[nodiscard]] nexo_status release() noexcept { return nexo_client_release(ptr_.get()); }

  [[nodiscard]] nexo_status send_calibration(const nexo_camera *cameras, std::size_t count) noexcept {
    return nexo_client_send_calibration(ptr_.get(), cameras, count);
  }

 private:
  std::unique_ptr<nexo_client, detail::ClientDeleter> ptr_;
};

}  // namespace nexo

#endif  // NEXO_HPP

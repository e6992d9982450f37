use thiserror::Error;

/// Why a calibration was refused. Every variant that concerns one camera names it and the
/// offending field, so that the message is actionable for whoever wrote the rig file.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalibError {
    #[error("cannot read rig file {path}: {message}")]
    Io { path: String, message: String },
    #[error("rig file is not valid: {0}")]
    Parse(String),
    #[error("rig has no cameras")]
    NoCameras,
    #[error("rig has {count} cameras, more than the compile-time maximum of {max}")]
    TooManyCameras { count: usize, max: usize },
    #[error("camera #{index}: name {name:?} is empty or longer than {max} bytes")]
    BadName {
        index: usize,
        name: String,
        max: usize,
    },
    #[error("camera {camera}: duplicate camera name")]
    DuplicateName { camera: String },
    #[error("camera {camera}: field `{field}` is not finite ({value})")]
    NonFinite {
        camera: String,
        field: &'static str,
        value: f64,
    },
    #[error("camera {camera}: field `{field}` must be > 0 (got {value})")]
    NonPositive {
        camera: String,
        field: &'static str,
        value: f64,
    },
    #[error("camera {camera}: field `{field}` must be a non-zero image size")]
    ZeroSize { camera: String, field: &'static str },
    #[error("camera {camera}: principal point `{field}` = {value} lies far outside the image [0, {size}]")]
    PrincipalPoint {
        camera: String,
        field: &'static str,
        value: f64,
        size: u32,
    },
    #[error(
        "camera {camera}: rotation matrix is not orthonormal (‖RᵀR − I‖ = {error:.3e} > 1e-4)"
    )]
    NotOrthonormal { camera: String, error: f64 },
    #[error("camera {camera}: rotation matrix has determinant {det:.6}, not +1 (a reflection)")]
    Determinant { camera: String, det: f64 },
    #[error("camera {camera}: rotation quaternion has norm {norm:.6}; it must be 1 within 1e-3")]
    QuaternionNorm { camera: String, norm: f64 },
    #[error("camera {camera}: give exactly one of `rotation` (quaternion w x y z) or `rotation_matrix` (9 numbers, row-major)")]
    RotationSpec { camera: String },
    #[error("camera {camera}: field `{field}` must have {expected} numbers, got {got}")]
    Arity {
        camera: String,
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("camera {camera}: `distortion_model` {value:?} is not one of none, plumb_bob, rational_polynomial, equidistant")]
    UnknownLensModel { camera: String, value: String },
    #[error("camera {camera}: field `distortion`: {reason}")]
    Distortion { camera: String, reason: String },
    #[error("camera {camera}: the {model} distortion is not monotone over the image: it turns at normalized radius {limit:.4}, inside the image's inscribed circle ({radius:.4})")]
    LensDomain {
        camera: String,
        model: &'static str,
        radius: f64,
        limit: f64,
    },
    #[error("camera {camera}: unknown field `{field}`")]
    UnknownField { camera: String, field: String },
    #[error("import: {0}")]
    Import(String),
}

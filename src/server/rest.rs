//! The REST API (axum) over the same session manager as gRPC, for test tooling:
//! JSON batches in, poses out; errors are 4xx with `{"error": {"field", "reason"}}`.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::Router;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use metrics_exporter_prometheus::PrometheusHandle;
use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::geo::Geodetic;
use crate::sensors::Sample;
use crate::sensors::{ExternalVelocitySample, GnssSample, ImuSample, OnboardSample};
use crate::session::{ManagerError, OpenSpec, SessionManager};
use crate::velocity::registry::{Geometry, SourceError};

use super::auth::{AuthError, Caller};
use super::convert;
use super::guard::{Guard, Refusal};
use super::proto as pb;

/// What the handlers share.
#[derive(Clone)]
pub struct Rest {
    /// The sessions.
    pub manager: Arc<SessionManager>,
    /// Who may call, and how much.
    pub guard: Arc<Guard>,
    /// Prometheus text for `/metrics`.
    pub metrics: Option<PrometheusHandle>,
    /// Set while serving; cleared on shutdown (`/readyz`).
    pub ready: Arc<std::sync::atomic::AtomicBool>,
    /// The session store's side of opens, batches and closes.
    pub persist: super::persist::Persist,
    /// The live view's streams.
    pub live: super::live::Live,
}

pub(super) struct ApiError(pub StatusCode, pub String, pub String);

/// The body of every 4xx: `{"error": {"field", "reason"}}`.
#[derive(Serialize, utoipa::ToSchema)]
pub(super) struct ErrorJson {
    error: ErrorDetailJson,
}

/// What was wrong.
#[derive(Serialize, utoipa::ToSchema)]
struct ErrorDetailJson {
    /// The field (a JSON path such as `imu[2].accel`, or `authorization`, `rate`, ...);
    /// empty for the body as a whole.
    field: String,
    /// What is wrong with it.
    reason: String,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorJson {
            error: ErrorDetailJson {
                field: self.1,
                reason: self.2,
            },
        };
        (self.0, axum::Json(body)).into_response()
    }
}

impl From<ApiError> for Response {
    fn from(e: ApiError) -> Response {
        e.into_response()
    }
}

impl From<ManagerError> for ApiError {
    fn from(e: ManagerError) -> Self {
        let code = match &e {
            ManagerError::NotFound(_) | ManagerError::NoCalibration => StatusCode::NOT_FOUND,
            ManagerError::Full(_) => {
                super::metrics::refusal("server_full");
                StatusCode::TOO_MANY_REQUESTS
            }
            ManagerError::Quota(_) => {
                super::metrics::refusal("session_quota");
                StatusCode::TOO_MANY_REQUESTS
            }
            ManagerError::Source(SourceError::Model(_)) => StatusCode::FAILED_DEPENDENCY,
            ManagerError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            _ => StatusCode::BAD_REQUEST,
        };
        match e {
            ManagerError::Invalid { field, reason } => ApiError(code, field, reason),
            ManagerError::Batch(b) => ApiError(code, body_path(&b.field), b.reason),
            ManagerError::NotFound(id) => ApiError(
                code,
                "session_id".into(),
                format!("session {id:?} not found (unknown, closed or evicted)"),
            ),
            other @ ManagerError::NoCalibration => {
                let text = other.to_string();
                let reason = text
                    .strip_prefix("vehicle_id: ")
                    .unwrap_or(&text)
                    .to_string();
                ApiError(code, "vehicle_id".into(), reason)
            }
            ManagerError::Source(e) => ApiError(code, "velocity_source".into(), e.to_string()),
            other => ApiError(code, String::new(), other.to_string()),
        }
    }
}

/// `"field: reason"` as the JSON error's two parts.
fn split(text: &str) -> (String, String) {
    match text.split_once(": ") {
        Some((f, r)) => (f.to_string(), r.to_string()),
        None => (String::new(), text.to_string()),
    }
}

/// A refusal at the door: 401 (with `WWW-Authenticate`), 403, or 429 (with
/// `Retry-After`).
fn refusal(r: Refusal) -> Response {
    let (field, reason) = split(&r.to_string());
    match &r {
        Refusal::Auth(e) if e.unauthenticated() => (
            [(header::WWW_AUTHENTICATE, "Bearer")],
            ApiError(StatusCode::UNAUTHORIZED, field, reason),
        )
            .into_response(),
        Refusal::Auth(_) => ApiError(StatusCode::FORBIDDEN, field, reason).into_response(),
        Refusal::Rate { retry_ms, .. } => (
            [(header::RETRY_AFTER, retry_ms.div_ceil(1000).to_string())],
            ApiError(StatusCode::TOO_MANY_REQUESTS, field, reason),
        )
            .into_response(),
    }
}

/// The caller of a request, let in by the guard (its `Authorization: Bearer` token, or
/// its address without authentication).
pub(super) struct Admitted(pub Caller);

impl axum::extract::FromRequestParts<Rest> for Admitted {
    type Rejection = Response;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        s: &Rest,
    ) -> Result<Self, Response> {
        let token = parts
            .headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        let peer = parts
            .extensions
            .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
            .map(|c| c.0.ip());
        s.guard.admit(token, peer).map(Admitted).map_err(refusal)
    }
}

fn forbidden(s: &Rest, e: AuthError) -> Response {
    refusal(Refusal::Auth(s.guard.forbidden(e)))
}

/// May `caller` act on session `id` (its vehicle's)? An unknown session is 404.
pub(super) fn may_touch(s: &Rest, caller: &Caller, id: &str) -> Result<(), Response> {
    if caller.sees_all() {
        return Ok(());
    }
    let vehicle = s
        .manager
        .vehicle_of(id)
        .map_err(|e| ApiError::from(e).into_response())?;
    caller
        .may_act_for(&vehicle, "session_id")
        .map_err(|e| forbidden(s, e))
}

/// A batch's field as the shared checks name it, after the proto
/// (`samples.imu[3].accel.x`), as the path in a REST body (`imu[3].accel[0]`): no
/// `samples` around the streams, vectors as arrays. The batch as a whole stays
/// `samples`.
fn body_path(field: &str) -> String {
    let Some(path) = field.strip_prefix("samples.") else {
        return field.to_string();
    };
    for (axis, index) in [(".x", "[0]"), (".y", "[1]"), (".z", "[2]")] {
        if let Some(vector) = path.strip_suffix(axis) {
            return format!("{vector}{index}");
        }
    }
    path.to_string()
}

/// Parses a JSON body, naming the path of a bad field (`imu[2].accel`). Neither the
/// path nor the reason echoes a client's string whole: serde quotes a value of the
/// wrong type and an unknown key in full.
fn parse<T: serde::de::DeserializeOwned>(body: &Bytes) -> Result<T, ApiError> {
    let de = &mut serde_json::Deserializer::from_slice(body);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        ApiError(
            StatusCode::BAD_REQUEST,
            if path == "." {
                String::new()
            } else {
                crate::velocity::registry::shown(&path)
            },
            elided(&e.into_inner().to_string()),
        )
    })
}

/// A parser's message with every quoted part (`"..."`, `` `...` ``) cut to 32
/// characters, and the whole to 400.
fn elided(message: &str) -> String {
    const QUOTED: usize = 32;
    const WHOLE: usize = 400;
    let mut out = String::new();
    let mut kept = 0;
    let mut push = |out: &mut String, c: char| {
        out.push(c);
        kept += 1;
        kept < WHOLE
    };
    // inside a quote: its closing character, how many of its characters so far, and
    // whether the last one was a backslash
    let mut quote: Option<(char, usize, bool)> = None;
    for c in message.chars() {
        let room = match &mut quote {
            Some((q, n, escaped)) if c == *q && !*escaped => {
                let cut = *n > QUOTED;
                quote = None;
                (!cut || push(&mut out, '…')) && push(&mut out, c)
            }
            Some((_, n, escaped)) => {
                *escaped = c == '\\' && !*escaped;
                *n += 1;
                *n > QUOTED || push(&mut out, c)
            }
            None => {
                if c == '"' || c == '`' {
                    quote = Some((c, 0, false));
                }
                push(&mut out, c)
            }
        };
        if !room {
            out.push('…');
            break;
        }
    }
    out
}

#[derive(Debug, Deserialize, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct MountJson {
    #[serde(default, deserialize_with = "vec3")]
    #[schema(schema_with = lever_arm)]
    position_m: [f64; 3],
    #[serde(default, deserialize_with = "vec3")]
    #[schema(schema_with = angles)]
    rpy_rad: [f64; 3],
    /// `mount: auto` (IMU only): the session estimates the rotation; `rpy_rad` is ignored.
    #[serde(default)]
    auto: bool,
}

/// The GNSS antenna: a point, so a position only (a zero rotation and `auto: false`,
/// which a proto's mount written out in full carries, are taken as left out).
#[derive(Debug, Deserialize, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct AntennaJson {
    #[serde(default, deserialize_with = "vec3")]
    #[schema(schema_with = lever_arm)]
    position_m: [f64; 3],
    /// Zeros only.
    #[serde(default, deserialize_with = "vec3")]
    #[schema(schema_with = no_rotation)]
    rpy_rad: [f64; 3],
    /// `false` only.
    #[serde(default)]
    auto: bool,
}

/// An antenna's rotation: three zeros.
fn no_rotation() -> utoipa::openapi::schema::Array {
    vec3_schema(0.0, 0.0, "zero: an antenna is a point")
}

/// The schema of three numbers within ±`max` (`min_abs`: each at least that).
fn vec3_schema(min: f64, max: f64, what: &str) -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, Type};
    ArrayBuilder::new()
        .items(
            ObjectBuilder::new()
                .schema_type(Type::Number)
                .minimum(Some(min))
                .maximum(Some(max)),
        )
        .min_items(Some(3))
        .max_items(Some(3))
        .description(Some(what))
        .build()
}

fn lever_arm() -> utoipa::openapi::schema::Array {
    vec3_schema(-20.0, 20.0, "x, y, z (m) in the vehicle frame; within 20 m")
}

fn angles() -> utoipa::openapi::schema::Array {
    use std::f64::consts::PI;
    vec3_schema(-PI, PI, "roll, pitch, yaw (rad)")
}

fn accel3() -> utoipa::openapi::schema::Array {
    let l = crate::sensors::LIMITS.accel;
    vec3_schema(-l, l, "specific force x, y, z (m/s²), sensor frame")
}

fn gyro3() -> utoipa::openapi::schema::Array {
    let l = crate::sensors::LIMITS.gyro;
    vec3_schema(-l, l, "angular rate x, y, z (rad/s), sensor frame")
}

fn position3() -> utoipa::openapi::schema::Array {
    let l = crate::sensors::LIMITS.position;
    vec3_schema(-l, l, "east, north, up (m) of the session's ENU origin")
}

fn sigma3() -> utoipa::openapi::schema::Array {
    let l = &crate::sensors::LIMITS;
    vec3_schema(l.min_sigma, l.sigma, "one-sigma east, north, up (m)")
}

/// Three numbers, with a message that says so when there are more or fewer.
fn vec3<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    let v: Vec<f64> = Vec::deserialize(d)?;
    <[f64; 3]>::try_from(v.as_slice()).map_err(|_| {
        serde::de::Error::custom(format!("expected 3 numbers (x, y, z), got {}", v.len()))
    })
}

#[derive(Debug, Deserialize, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct VehicleJson {
    /// 0 or absent (unknown), or 0.5 .. 20 m.
    #[serde(default)]
    #[schema(minimum = 0.0, maximum = 20.0)]
    wheelbase_m: f64,
    /// 0 or absent (unknown), or up to the wheelbase.
    #[serde(default)]
    #[schema(minimum = 0.0, maximum = 20.0)]
    cog_to_front_axle_m: f64,
    /// 0 or absent (unknown: the kinematic source needs it), or 1 .. 50.
    #[serde(default)]
    #[schema(minimum = 0.0, maximum = 50.0)]
    steering_ratio: Option<f64>,
    /// Rear track width (m): 0 or absent (unknown: a bundle with derived channels may
    /// need it), or 0.3 .. 5.
    #[serde(default)]
    #[schema(minimum = 0.0, maximum = 5.0)]
    track_rear_m: Option<f64>,
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct OriginJson {
    #[schema(minimum = -90.0, maximum = 90.0)]
    lat_deg: f64,
    #[schema(minimum = -180.0, maximum = 180.0)]
    lon_deg: f64,
    #[serde(default)]
    #[schema(minimum = -1000.0, maximum = 10000.0)]
    alt_m: f64,
}

/// `POST /v1/sessions`.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct OpenJson {
    /// 1 to 128 characters, no control or invisible formatting characters.
    #[schema(min_length = 1, max_length = 128)]
    vehicle_id: String,
    #[serde(default)]
    velocity_source: String,
    #[serde(default)]
    #[schema(max_length = 64)]
    model: String,
    #[serde(default)]
    imu: Option<MountJson>,
    #[serde(default)]
    gnss_antenna: AntennaJson,
    #[serde(default)]
    vehicle: VehicleJson,
    #[serde(default)]
    origin: Option<OriginJson>,
    #[serde(default)]
    #[schema(minimum = 0.0, maximum = 1000.0)]
    output_rate_hz: f64,
    /// m/s²: 0 or absent (9.80665), or between 9 and 10.5.
    #[serde(default)]
    #[schema(minimum = 0.0, exclusive_maximum = 10.5)]
    gravity_mps2: Option<f64>,
    /// navigation (default), tactical, automotive, consumer.
    #[serde(default)]
    imu_grade: String,
    /// Start without the vehicle's stored calibration (`GET
    /// /v1/vehicles/{id}/calibration`): its tyres, sensors or mounts changed.
    #[serde(default)]
    fresh_calibration: bool,
    /// Replace the vehicle's live session instead of resuming it (a vehicle whose clock
    /// restarted); the old one is closed.
    #[serde(default)]
    fresh: bool,
    /// A snapshot from `GET /v1/sessions/{id}` to continue from (base64).
    #[serde(default)]
    #[schema(format = Byte)]
    snapshot: String,
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct ImuJson {
    #[schema(minimum = -1e10, maximum = 1e10)]
    t: f64,
    #[serde(deserialize_with = "vec3")]
    #[schema(schema_with = accel3)]
    accel: [f64; 3],
    #[serde(deserialize_with = "vec3")]
    #[schema(schema_with = gyro3)]
    gyro: [f64; 3],
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct OnboardJson {
    #[schema(minimum = -1e10, maximum = 1e10)]
    t: f64,
    #[schema(minimum = -150.0, maximum = 150.0)]
    speedometer: f64,
    #[schema(minimum = -20.0, maximum = 20.0)]
    steering_wheel_angle: f64,
    #[schema(minimum = -50.0, maximum = 50.0)]
    yaw_rate: f64,
    #[schema(minimum = -1000.0, maximum = 1000.0)]
    lateral_acceleration: f64,
    #[schema(minimum = -1e8, maximum = 1e8)]
    brake_pressure: f64,
    #[schema(minimum = -150.0, maximum = 150.0)]
    wheel_speed_fl: f64,
    #[schema(minimum = -150.0, maximum = 150.0)]
    wheel_speed_fr: f64,
    #[schema(minimum = -150.0, maximum = 150.0)]
    wheel_speed_rl: f64,
    #[schema(minimum = -150.0, maximum = 150.0)]
    wheel_speed_rr: f64,
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct GnssJson {
    #[schema(minimum = -1e10, maximum = 1e10)]
    t: f64,
    #[serde(deserialize_with = "vec3")]
    #[schema(schema_with = position3)]
    position: [f64; 3],
    #[serde(deserialize_with = "vec3")]
    #[schema(schema_with = sigma3)]
    sigma: [f64; 3],
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct ExternalJson {
    #[schema(minimum = -1e10, maximum = 1e10)]
    t: f64,
    #[schema(minimum = -150.0, maximum = 150.0)]
    vx: f64,
    #[schema(minimum = -150.0, maximum = 150.0)]
    vy: f64,
}

/// `POST /v1/sessions/{id}/samples`.
#[derive(Debug, Deserialize, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct BatchJson {
    #[serde(default)]
    imu: Vec<ImuJson>,
    #[serde(default)]
    onboard: Vec<OnboardJson>,
    #[serde(default)]
    gnss: Vec<GnssJson>,
    #[serde(default)]
    external_velocity: Vec<ExternalJson>,
}

impl BatchJson {
    fn samples(self) -> Vec<(usize, Sample)> {
        let mut v = Vec::new();
        v.extend(self.imu.into_iter().enumerate().map(|(i, s)| {
            (
                i,
                Sample::Imu(ImuSample {
                    t: s.t,
                    accel: Vector3::from(s.accel),
                    gyro: Vector3::from(s.gyro),
                }),
            )
        }));
        v.extend(self.onboard.into_iter().enumerate().map(|(i, s)| {
            (
                i,
                Sample::Onboard(OnboardSample {
                    t: s.t,
                    speedometer: s.speedometer,
                    steering_wheel_angle: s.steering_wheel_angle,
                    yaw_rate: s.yaw_rate,
                    lateral_acceleration: s.lateral_acceleration,
                    brake_pressure: s.brake_pressure,
                    wheel_speed_fl: s.wheel_speed_fl,
                    wheel_speed_fr: s.wheel_speed_fr,
                    wheel_speed_rl: s.wheel_speed_rl,
                    wheel_speed_rr: s.wheel_speed_rr,
                }),
            )
        }));
        v.extend(self.gnss.into_iter().enumerate().map(|(i, s)| {
            (
                i,
                Sample::Gnss(GnssSample {
                    t: s.t,
                    position: Vector3::from(s.position),
                    sigma: Vector3::from(s.sigma),
                }),
            )
        }));
        v.extend(
            self.external_velocity
                .into_iter()
                .enumerate()
                .map(|(i, s)| {
                    (
                        i,
                        Sample::ExternalVelocity(ExternalVelocitySample {
                            t: s.t,
                            velocity: Vector2::new(s.vx, s.vy),
                        }),
                    )
                }),
        );
        v
    }
}

/// `GET /v1/sessions/{id}`: `driftless.v1.SessionState`, its snapshot in base64 (as
/// proto3's JSON mapping writes bytes).
#[derive(Serialize, utoipa::ToSchema)]
struct SessionState {
    info: pb::SessionInfo,
    /// Absent before the filter runs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pose: Option<pb::Pose>,
    /// 15x15 covariance of the navigation error state [p, v, dtheta, b_a, b_w],
    /// row-major; empty before the filter starts.
    covariance15: Vec<f64>,
    /// Bytes to resume from (`snapshot` of `POST /v1/sessions`), base64.
    #[schema(format = Byte)]
    snapshot: String,
}

/// The session an open request asks for.
fn open_spec(o: OpenJson) -> Result<OpenSpec, ApiError> {
    Ok(OpenSpec {
        vehicle_id: o.vehicle_id,
        source: o.velocity_source,
        model: o.model,
        imu_position: o.imu.as_ref().map_or([0.0; 3], |m| m.position_m),
        imu_rpy: o.imu.as_ref().map_or([0.0; 3], |m| m.rpy_rad),
        mount_auto: o.imu.as_ref().map(|m| m.auto),
        imu_grade: crate::server::convert::grade(&o.imu_grade).map_err(ApiError::from)?,
        antenna: crate::server::convert::antenna_mount(
            o.gnss_antenna.position_m,
            o.gnss_antenna.rpy_rad,
            o.gnss_antenna.auto,
        )
        .map_err(ApiError::from)?,
        geometry: Geometry {
            wheelbase_m: o.vehicle.wheelbase_m,
            cog_to_front_axle_m: o.vehicle.cog_to_front_axle_m,
            // 0 is unknown, as in the proto (where 0 is also what an unset field reads)
            steering_ratio: o.vehicle.steering_ratio.filter(|v| *v != 0.0),
            track_rear_m: o.vehicle.track_rear_m.filter(|v| *v != 0.0),
        },
        origin: o.origin.map(|g| Geodetic {
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
        }),
        gravity: o
            .gravity_mps2
            .filter(|g| *g != 0.0)
            .unwrap_or(crate::units::G),
        output_rate_hz: o.output_rate_hz,
        snapshot: {
            use base64::Engine;
            base64::engine::general_purpose::STANDARD
                .decode(o.snapshot.as_bytes())
                .map_err(|_| {
                    ApiError(
                        StatusCode::BAD_REQUEST,
                        "snapshot".into(),
                        "not base64".into(),
                    )
                })?
        },
        fresh_calibration: o.fresh_calibration,
        fresh: o.fresh,
    })
}

/// The fuzz targets' way in (`server::fuzz`): an open request's body as the session it
/// asks for.
pub(super) fn fuzz_open(body: &[u8]) -> Option<OpenSpec> {
    open_spec(parse(&Bytes::copy_from_slice(body)).ok()?).ok()
}

/// A batch's body as its samples.
pub(super) fn fuzz_batch(body: &[u8]) -> Option<Vec<(usize, Sample)>> {
    parse::<BatchJson>(&Bytes::copy_from_slice(body))
        .ok()
        .map(BatchJson::samples)
}

/// The body of `POST /v1/sessions/{id}/samples` carrying `samples` (the fuzz seeds).
pub(super) fn fuzz_batch_json(samples: &[Sample]) -> String {
    let (mut imu, mut onboard, mut gnss, mut external) = (vec![], vec![], vec![], vec![]);
    for s in samples {
        match s {
            Sample::Imu(s) => imu.push(json!({"t": s.t, "accel": s.accel.as_slice(), "gyro": s.gyro.as_slice()})),
            Sample::Onboard(s) => onboard.push(json!({
                "t": s.t, "speedometer": s.speedometer, "steering_wheel_angle": s.steering_wheel_angle,
                "yaw_rate": s.yaw_rate, "lateral_acceleration": s.lateral_acceleration,
                "brake_pressure": s.brake_pressure, "wheel_speed_fl": s.wheel_speed_fl,
                "wheel_speed_fr": s.wheel_speed_fr, "wheel_speed_rl": s.wheel_speed_rl,
                "wheel_speed_rr": s.wheel_speed_rr,
            })),
            Sample::Gnss(s) => gnss.push(json!({"t": s.t, "position": s.position.as_slice(), "sigma": s.sigma.as_slice()})),
            Sample::ExternalVelocity(s) => external.push(json!({"t": s.t, "vx": s.velocity.x, "vy": s.velocity.y})),
        }
    }
    json!({"imu": imu, "onboard": onboard, "gnss": gnss, "external_velocity": external}).to_string()
}

/// Opens a session for a vehicle (or resumes its live one: 200 instead of 201).
#[utoipa::path(post, path = "/v1/sessions", request_body = OpenJson,
    responses((status = 201, description = "opened", body = pb::SessionInfo), (status = 200, description = "resumed", body = pb::SessionInfo),
              (status = 400, description = "a field is wrong (the body names it)", body = ErrorJson), (status = 401, description = "no valid token (with jwks_file)", body = ErrorJson), (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = ErrorJson), (status = 429, description = "at max_sessions, over the caller's rate, or at its session quota", body = ErrorJson), (status = 415, description = "the body is not Content-Type: application/json", body = ErrorJson), (status = 503, description = "the server is draining: open again (another replica takes the session)", body = ErrorJson)))]
async fn create(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    body: Bytes,
) -> Result<Response, Response> {
    // a draining server says so first, as gRPC's CreateSession does: the request goes
    // to another replica whatever is in it
    if !s.ready.load(std::sync::atomic::Ordering::SeqCst) {
        return Err(ApiError(
            StatusCode::SERVICE_UNAVAILABLE,
            String::new(),
            "the server is draining: open the session again (another replica takes it)".into(),
        )
        .into());
    }
    let spec = open_spec(parse(&body)?)?;
    crate::session::check_vehicle_id(&spec.vehicle_id).map_err(ApiError::from)?;
    caller
        .may_act_for(&spec.vehicle_id, "vehicle_id")
        .map_err(|e| forbidden(&s, e))?;
    let i = s
        .persist
        .open(spec, s.guard.session_quota(&caller))
        .await
        .map_err(ApiError::from)?;
    let code = if i.resumed {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((code, axum::Json(convert::info(&i))).into_response())
}

/// Applies a batch of samples whole (or refuses it whole); the poses it yields.
#[utoipa::path(post, path = "/v1/sessions/{id}/samples", request_body = BatchJson, params(("id" = String, Path, description = "session id")),
    responses((status = 200, description = "the poses it yields (`driftless.v1.PoseBatch`)", body = pb::PoseBatch), (status = 400, description = "refused; the session is unchanged", body = ErrorJson),
              (status = 404, description = "unknown session", body = ErrorJson), (status = 409, description = "the session moved: its vehicle opened a newer session (with a session store), which holds the state", body = ErrorJson), (status = 503, description = "the server is draining: open the session again and resend after its acknowledged_t", body = ErrorJson), (status = 413, description = "body over max_message_bytes", body = ErrorJson), (status = 401, description = "no valid token (with jwks_file)", body = ErrorJson), (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = ErrorJson), (status = 429, description = "at max_sessions, over the caller's rate, or at its session quota", body = ErrorJson), (status = 415, description = "the body is not Content-Type: application/json", body = ErrorJson)))]
async fn push(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    Path(id): Path<String>,
    body: Bytes,
) -> Result<Response, Response> {
    // unknown sessions before body errors: the session is what the client got wrong
    if let Some(vehicle) = s.persist.moved_vehicle(&id) {
        // told only to the vehicle's own (or an operator): the id is another's otherwise
        caller
            .may_act_for(&vehicle, "session_id")
            .map_err(|e| forbidden(&s, e))?;
        return Err(ApiError(
            StatusCode::CONFLICT,
            "session_id".into(),
            super::persist::MOVED.into(),
        )
        .into());
    }
    may_touch(&s, &caller, &id)?;
    s.manager.get(&id).map_err(ApiError::from)?;
    // the drain has stored the session: a batch taken now would be lost with the replica
    if !s.ready.load(std::sync::atomic::Ordering::SeqCst) {
        return Err(ApiError(
            StatusCode::SERVICE_UNAVAILABLE,
            String::new(),
            "the server is draining: open the session again (another replica takes it) and \
             resend the samples after its acknowledged_t"
                .into(),
        )
        .into());
    }
    let batch: BatchJson = parse(&body)?;
    let pushed = super::push(&s.manager, &id, batch.samples())
        .await
        .map_err(ApiError::from)?;
    let out = convert::pose_batch(&pushed, s.persist.after_push(&id));
    Ok(axum::Json(out).into_response())
}

/// The session as `driftless.v1.SessionState`: its info, current pose, the 15x15
/// navigation covariance (row-major; empty before the filter starts) and its snapshot
/// (base64, as proto3's JSON mapping writes bytes).
#[utoipa::path(get, path = "/v1/sessions/{id}", params(("id" = String, Path, description = "session id")),
    responses((status = 200, description = "the session (`driftless.v1.SessionState`)", body = SessionState), (status = 404, description = "unknown session", body = ErrorJson), (status = 401, description = "no valid token (with jwks_file)", body = ErrorJson), (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = ErrorJson), (status = 429, description = "at max_sessions, over the caller's rate, or at its session quota", body = ErrorJson)))]
async fn get_one(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    Path(id): Path<String>,
) -> Result<Response, Response> {
    use base64::Engine;
    may_touch(&s, &caller, &id)?;
    let v = super::unblocked(&s.manager, &id.clone(), move |manager| {
        manager.with(&id, |m| SessionState {
            info: convert::info(&m.info()),
            pose: m.current().map(|p| convert::pose(&p)),
            covariance15: m.covariance15().unwrap_or_default(),
            snapshot: base64::engine::general_purpose::STANDARD.encode(m.snapshot()),
        })
    })
    .await
    .map_err(ApiError::from)?;
    Ok(axum::Json(v).into_response())
}

/// Back to uninitialised with the same configuration (`ResetSession`).
#[utoipa::path(post, path = "/v1/sessions/{id}/reset", params(("id" = String, Path, description = "session id")),
    responses((status = 200, description = "reset", body = pb::SessionInfo), (status = 404, description = "unknown session", body = ErrorJson), (status = 401, description = "no valid token (with jwks_file)", body = ErrorJson), (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = ErrorJson), (status = 429, description = "at max_sessions, over the caller's rate, or at its session quota", body = ErrorJson)))]
async fn reset(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    Path(id): Path<String>,
) -> Result<Response, Response> {
    may_touch(&s, &caller, &id)?;
    let i = super::unblocked(&s.manager, &id.clone(), move |m| m.reset(&id))
        .await
        .map_err(ApiError::from)?;
    // stored before the answer, as gRPC's reset
    s.persist.flush(&i.session_id).await;
    Ok(axum::Json(convert::info(&i)).into_response())
}

/// Closes a session.
#[utoipa::path(delete, path = "/v1/sessions/{id}", params(("id" = String, Path, description = "session id")),
    responses((status = 200, description = "closed", body = pb::SessionInfo), (status = 404, description = "unknown session", body = ErrorJson), (status = 401, description = "no valid token (with jwks_file)", body = ErrorJson), (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = ErrorJson), (status = 429, description = "at max_sessions, over the caller's rate, or at its session quota", body = ErrorJson)))]
async fn delete(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    Path(id): Path<String>,
) -> Result<Response, Response> {
    may_touch(&s, &caller, &id)?;
    let i = super::unblocked(&s.manager, &id.clone(), move |m| m.close(&id))
        .await
        .map_err(ApiError::from)?;
    s.persist.closed(&i).await;
    Ok(axum::Json(convert::info(&i)).into_response())
}

/// What a vehicle's sessions learned about its velocity sources while GNSS was good
/// (its live session's over its last closed one's): its next session starts from it.
#[utoipa::path(get, path = "/v1/vehicles/{id}/calibration", params(("id" = String, Path, description = "vehicle id")),
    responses((status = 200, description = "its calibration (`driftless.v1.VehicleCalibration`)", body = pb::VehicleCalibration),
              (status = 404, description = "no calibration for this vehicle", body = ErrorJson), (status = 401, description = "no valid token (with jwks_file)", body = ErrorJson), (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = ErrorJson), (status = 429, description = "at max_sessions, over the caller's rate, or at its session quota", body = ErrorJson)))]
async fn vehicle_calibration(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    Path(id): Path<String>,
) -> Result<Response, Response> {
    caller
        .may_act_for(&id, "vehicle_id")
        .map_err(|e| forbidden(&s, e))?;
    s.persist.load_calibration(&id).await;
    let c = s.manager.vehicle_calibration(&id).map_err(ApiError::from)?;
    Ok(axum::Json(convert::vehicle_calibration(&id, &c)).into_response())
}

/// The live sessions.
#[utoipa::path(get, path = "/v1/sessions", responses((status = 200, description = "the live sessions (`driftless.v1.ListSessionsResponse`)", body = pb::ListSessionsResponse), (status = 401, description = "no valid token (with jwks_file)", body = ErrorJson), (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = ErrorJson), (status = 429, description = "at max_sessions, over the caller's rate, or at its session quota", body = ErrorJson)))]
async fn list(State(s): State<Rest>, Admitted(caller): Admitted) -> Response {
    // a vehicle sees its own sessions; operators every vehicle's
    let sessions = super::listed(&s.manager, &caller)
        .await
        .iter()
        .map(convert::info)
        .collect();
    axum::Json(pb::ListSessionsResponse { sessions }).into_response()
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "alive")))]
async fn healthz() -> Response {
    axum::Json(json!({"status": "ok"})).into_response()
}

/// Readiness: 503 once shutting down.
#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "ready"), (status = 503, description = "shutting down")))]
async fn readyz(State(s): State<Rest>) -> Response {
    if s.ready.load(std::sync::atomic::Ordering::SeqCst) {
        axum::Json(json!({"status": "ready"})).into_response()
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            axum::Json(json!({"status": "shutting down"})),
        )
            .into_response()
    }
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus text format"), (status = 404, description = "served on a port of its own instead (metrics_addr)", body = ErrorJson)))]
async fn metrics(State(s): State<Rest>) -> Response {
    match &s.metrics {
        Some(h) => (
            [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
            h.render(),
        )
            .into_response(),
        None => (StatusCode::NOT_FOUND, "metrics are off").into_response(),
    }
}

/// Counts and times every request by its route (the matched pattern, not the path: ids
/// stay out of the labels) and status.
async fn timed(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or("unmatched", |p| p.as_str())
        .to_string();
    let method = req.method().to_string();
    let started = std::time::Instant::now();
    let res = next.run(req).await;
    super::metrics::http(route, method, res.status().as_u16(), started.elapsed());
    res
}

/// Request bodies are JSON: a POST with a body that does not say so (`Content-Type:
/// application/json`, or an `application/*+json` type) is refused with 415 before any
/// byte of it is parsed. A POST without a body (a reset) needs no type.
async fn json_only(
    req: axum::extract::Request,
    next: axum::middleware::Next,
    max: usize,
) -> Response {
    let headers = req.headers();
    let empty = headers.get(header::TRANSFER_ENCODING).is_none()
        && headers
            .get(header::CONTENT_LENGTH)
            .is_none_or(|v| v.as_bytes() == b"0");
    if req.method() == axum::http::Method::POST && !empty {
        let json = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .map(|v| {
                let mime = v
                    .split(';')
                    .next()
                    .unwrap_or("")
                    .trim()
                    .to_ascii_lowercase();
                mime == "application/json"
                    || (mime.starts_with("application/") && mime.ends_with("+json"))
            })
            .unwrap_or(false);
        if !json {
            // read the body first (bounded): answering over an unread body makes hyper
            // drop the connection, and a client that pools it sees the next call fail
            let _ = axum::body::to_bytes(req.into_body(), max).await;
            return ApiError(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "content-type".into(),
                "request bodies are JSON: send Content-Type: application/json".into(),
            )
            .into_response();
        }
    }
    next.run(req).await
}

/// A body declared larger than the limit is answered 413 at once, after reading what the
/// client sends of it (up to a bound): closing on unread bytes would reset the
/// connection, and the client would see a broken pipe instead of the answer.
async fn too_large(
    req: axum::extract::Request,
    next: axum::middleware::Next,
    max: usize,
) -> Response {
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if let Some(n) = declared
        && n > max as u64
    {
        let bound = (max as u64).saturating_mul(4).max(1 << 20);
        if n <= bound {
            let _ = axum::body::to_bytes(req.into_body(), n as usize).await;
        }
        return ApiError(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body".into(),
            format!("{n} bytes, more than max_message_bytes ({max})"),
        )
        .into_response();
    }
    next.run(req).await
}

/// A request body that has not all arrived `timeout` after its headers: the request is
/// answered 408 (an HTTP/1 connection then closes, the rest of the body unread; on
/// HTTP/2 the stream ends). The body is
/// still read where the handler reads it, after the caller is authenticated; only its
/// reading is bounded.
async fn body_deadline(
    req: axum::extract::Request,
    next: axum::middleware::Next,
    timeout: Duration,
) -> Response {
    // from the body itself: an HTTP/2 request needs neither Content-Length nor
    // Transfer-Encoding to carry one
    if axum::body::HttpBody::is_end_stream(req.body()) {
        return next.run(req).await;
    }
    let late = Arc::new(AtomicBool::new(false));
    let (parts, body) = req.into_parts();
    let body = axum::body::Body::from_stream(Deadline {
        body: body.into_data_stream(),
        at: Box::pin(tokio::time::sleep(timeout)),
        late: late.clone(),
    });
    let res = next
        .run(axum::extract::Request::from_parts(parts, body))
        .await;
    if late.load(Ordering::Relaxed) {
        return ApiError(
            StatusCode::REQUEST_TIMEOUT,
            "body".into(),
            format!(
                "the body did not all arrive within {} s of the headers (http_body_timeout_s)",
                timeout.as_secs_f64()
            ),
        )
        .into_response();
    }
    res
}

/// A body's data that ends in an error at a deadline.
struct Deadline {
    body: axum::body::BodyDataStream,
    at: std::pin::Pin<Box<tokio::time::Sleep>>,
    /// The deadline ended it.
    late: Arc<AtomicBool>,
}

impl tokio_stream::Stream for Deadline {
    type Item = Result<Bytes, axum::Error>;

    fn poll_next(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Self::Item>> {
        use std::task::Poll;
        if self.late.load(Ordering::Relaxed) {
            return Poll::Ready(None);
        }
        if let Poll::Ready(chunk) = std::pin::Pin::new(&mut self.body).poll_next(cx) {
            return Poll::Ready(chunk);
        }
        if self.at.as_mut().poll(cx).is_ready() {
            self.late.store(true, Ordering::Relaxed);
            let e = std::io::Error::new(std::io::ErrorKind::TimedOut, "body deadline");
            return Poll::Ready(Some(Err(axum::Error::new(e))));
        }
        Poll::Pending
    }
}

/// Every 4xx carries the JSON error body, those that axum answers itself too (405 for a
/// wrong method, 413 for a body over the limit, a rejected path).
async fn json_errors(res: Response) -> Response {
    let status = res.status();
    let json = res
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if !status.is_client_error() || json {
        return res;
    }
    let field = match status {
        StatusCode::PAYLOAD_TOO_LARGE => "body",
        StatusCode::METHOD_NOT_ALLOWED => "method",
        StatusCode::URI_TOO_LONG => "uri",
        _ => "",
    };
    let reason = status
        .canonical_reason()
        .unwrap_or("client error")
        .to_ascii_lowercase();
    // the JSON body, with the headers that say more (405's Allow, 429's Retry-After)
    let mut out = ApiError(status, field.into(), reason).into_response();
    for name in [header::ALLOW, header::RETRY_AFTER, header::WWW_AUTHENTICATE] {
        if let Some(value) = res.headers().get(&name) {
            out.headers_mut().insert(name, value.clone());
        }
    }
    out
}

async fn not_found() -> ApiError {
    ApiError(
        StatusCode::NOT_FOUND,
        "path".into(),
        "no such endpoint".into(),
    )
}

/// The OpenAPI document of these handlers.
#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "driftless REST API",
        description = "Per-vehicle localization sessions: JSON batches in, poses out (the REST mirror of driftless.v1)."
    ),
    paths(
        create,
        push,
        get_one,
        reset,
        delete,
        list,
        vehicle_calibration,
        super::live::fleet,
        super::live::trace,
        healthz,
        readyz,
        metrics
    ),
    components(schemas(
        OpenJson,
        MountJson,
        VehicleJson,
        OriginJson,
        BatchJson,
        ImuJson,
        OnboardJson,
        GnssJson,
        ExternalJson,
        pb::SessionInfo,
        pb::PoseBatch,
        pb::Pose,
        pb::Vector3,
        pb::Geodetic,
        pb::VirtualVelocity,
        pb::Status,
        pb::RejectionCount,
        pb::SourceMonitor,
        SessionState,
        pb::ListSessionsResponse,
        pb::VehicleCalibration,
        pb::SourceCalibration,
        ErrorJson,
        ErrorDetailJson
    ))
)]
struct ApiDoc;

/// `GET /openapi.json`.
async fn openapi() -> Response {
    axum::Json(<ApiDoc as utoipa::OpenApi>::openapi()).into_response()
}

/// `/metrics` alone, for a port of its own.
pub fn metrics_router(state: Rest) -> Router {
    Router::new()
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .layer(axum::middleware::map_response(json_errors))
        .with_state(state)
}

/// What a request body may be.
#[derive(Debug, Clone, Copy)]
pub struct BodyLimits {
    /// Its most bytes (`max_message_bytes`).
    pub max_bytes: usize,
    /// How long after its headers all of it must have arrived (`http_body_timeout_s`).
    pub timeout: Duration,
}

/// The router; `metrics`: it serves `/metrics` (not when [`metrics_router`] serves it
/// on a port of its own). It runs on a Tokio runtime with timers (a body's read has a
/// deadline).
pub fn router(state: Rest, body: BodyLimits, metrics: bool) -> Router {
    let max_body = body.max_bytes;
    let routes = Router::new();
    let routes = if metrics {
        routes.route("/metrics", get(self::metrics))
    } else {
        routes
    };
    routes
        .route("/v1/sessions", get(list).post(create))
        .route("/v1/sessions/{id}", get(get_one).delete(delete))
        .route("/v1/sessions/{id}/samples", axum::routing::post(push))
        .route("/v1/sessions/{id}/reset", axum::routing::post(reset))
        .route("/v1/sessions/{id}/trace", get(super::live::trace))
        .route(
            "/v1/sessions/{id}/trace/events",
            get(super::live::trace_events),
        )
        .route("/v1/vehicles/{id}/calibration", get(vehicle_calibration))
        .route("/v1/fleet", get(super::live::fleet))
        .route("/v1/fleet/events", get(super::live::fleet_events))
        .route("/ui", get(super::ui::root))
        .route("/ui/", get(super::ui::index))
        .route("/ui/{file}", get(super::ui::asset))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/openapi.json", get(openapi))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(max_body))
        .layer(axum::middleware::from_fn(move |req, next| {
            json_only(req, next, max_body)
        }))
        .layer(axum::middleware::from_fn(move |req, next| {
            too_large(req, next, max_body)
        }))
        .layer(axum::middleware::from_fn(move |req, next| {
            body_deadline(req, next, body.timeout)
        }))
        .layer(axum::middleware::map_response(json_errors))
        .route_layer(axum::middleware::from_fn(timed))
        .with_state(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The OpenAPI document's bounds are the ones the server checks (`sensors::LIMITS`,
    /// `OpenSpec::validate`): written twice, they are kept equal here, so that a
    /// schema-invalid request is refused and the schema promises nothing it refuses.
    #[test]
    fn a_batchs_fields_are_named_as_the_body_has_them() {
        for (shared, body) in [
            ("samples.imu[3].accel.x", "imu[3].accel[0]"),
            ("samples.gnss[0].sigma.z", "gnss[0].sigma[2]"),
            ("samples.gnss[0].sigma", "gnss[0].sigma"),
            ("samples.onboard[1].t", "onboard[1].t"),
            ("samples.external_velocity[2].vx", "external_velocity[2].vx"),
            ("samples", "samples"),
        ] {
            assert_eq!(body_path(shared), body);
        }
    }

    #[test]
    fn a_parsers_message_keeps_its_words_and_cuts_the_clients() {
        let long = "a".repeat(1000);
        let m = elided(&format!(
            "invalid type: string \"{long}\", expected f64 at line 1 column 1020"
        ));
        assert_eq!(
            m,
            format!(
                "invalid type: string \"{}…\", expected f64 at line 1 column 1020",
                "a".repeat(32)
            )
        );
        // an escaped quote does not end the quote; a backticked key is cut the same way
        let m = elided(&format!("unknown field `{long}`, expected `vehicle_id`"));
        assert!(m.ends_with("…`, expected `vehicle_id`"), "{m}");
        let m = elided(&format!("string \"\\\"{long}\" and more"));
        assert!(m.ends_with("…\" and more"), "{m}");
        // short messages are left as they are; a long one is cut whole
        assert_eq!(elided("missing field `t`"), "missing field `t`");
        assert_eq!(elided(&"w ".repeat(1000)).chars().count(), 401);
    }

    #[test]
    fn the_documents_bounds_are_the_servers() {
        let doc = serde_json::to_value(<ApiDoc as utoipa::OpenApi>::openapi()).expect("json");
        let s = &doc["components"]["schemas"];
        let bound = |schema: &str, field: &str| {
            let f = &s[schema]["properties"][field];
            let f = if f["type"] == "array" { &f["items"] } else { f };
            (
                f["minimum"].as_f64().expect("minimum"),
                f["maximum"].as_f64().expect("maximum"),
            )
        };
        let l = &crate::sensors::LIMITS;
        let t = crate::sensors::MAX_TIME_S;
        for schema in ["ImuJson", "OnboardJson", "GnssJson", "ExternalJson"] {
            assert_eq!(bound(schema, "t"), (-t, t), "{schema}.t");
        }
        assert_eq!(bound("ImuJson", "accel"), (-l.accel, l.accel));
        assert_eq!(bound("ImuJson", "gyro"), (-l.gyro, l.gyro));
        for f in [
            "speedometer",
            "wheel_speed_fl",
            "wheel_speed_fr",
            "wheel_speed_rl",
            "wheel_speed_rr",
        ] {
            assert_eq!(bound("OnboardJson", f), (-l.speed, l.speed), "{f}");
        }
        assert_eq!(
            bound("OnboardJson", "steering_wheel_angle"),
            (-l.steering, l.steering)
        );
        assert_eq!(bound("OnboardJson", "yaw_rate"), (-l.gyro, l.gyro));
        assert_eq!(
            bound("OnboardJson", "lateral_acceleration"),
            (-l.accel, l.accel)
        );
        assert_eq!(
            bound("OnboardJson", "brake_pressure"),
            (-l.pressure, l.pressure)
        );
        assert_eq!(bound("ExternalJson", "vx"), (-l.speed, l.speed));
        assert_eq!(bound("GnssJson", "position"), (-l.position, l.position));
        assert_eq!(bound("GnssJson", "sigma"), (l.min_sigma, l.sigma));
        // and the open request's, against what OpenSpec::validate refuses
        let refused = |edit: &dyn Fn(&mut OpenSpec)| {
            let mut spec = OpenSpec::new("car", "none");
            edit(&mut spec);
            spec.validate().is_err()
        };
        let (lo, hi) = bound("MountJson", "position_m");
        assert!(
            !refused(&|s| s.imu_position[0] = hi) && refused(&|s| s.imu_position[0] = hi + 1e-9)
        );
        assert!(
            !refused(&|s| s.imu_position[0] = lo) && refused(&|s| s.imu_position[0] = lo - 1e-9)
        );
        let (lo, hi) = bound("MountJson", "rpy_rad");
        assert!(!refused(&|s| s.imu_rpy[2] = hi) && refused(&|s| s.imu_rpy[2] = hi + 1e-9));
        assert!(!refused(&|s| s.imu_rpy[2] = lo) && refused(&|s| s.imu_rpy[2] = lo - 1e-9));
        let (lo, hi) = bound("OpenJson", "output_rate_hz");
        assert!(!refused(&|s| s.output_rate_hz = hi) && refused(&|s| s.output_rate_hz = hi + 1e-9));
        assert!(!refused(&|s| s.output_rate_hz = lo) && refused(&|s| s.output_rate_hz = lo - 1e-9));
        let id = &s["OpenJson"]["properties"]["vehicle_id"];
        let max = id["maxLength"].as_u64().expect("maxLength") as usize;
        assert_eq!(max, crate::session::MAX_VEHICLE_ID);
        assert_eq!(id["minLength"], 1);
    }
}

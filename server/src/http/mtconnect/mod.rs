//! The MTConnect agent (standard 2.4) at `/mtconnect`: `/probe`, `/current`,
//! `/sample`, `/assets` (MTConnect Part 1 "Overview and Fundamentals" §8
//! "REST protocol"), and `/{device}/probe|current|sample` for the one
//! device (by name or uuid). XML by default; JSON with `Accept: application/json`
//! or `?format=json`. With `interval=` (ms), `/current` and `/sample` stream
//! documents as `multipart/x-mixed-replace` parts (Part 1 §8.3.4): at most
//! one every `interval`, and an empty one after `heartbeat` ms with no new
//! data, so a client can tell a quiet cell from a dead link.
//!
//! Source of truth: the `CellEvent` broadcast. `cell_status` snapshots fill
//! the device's data items, job events fill PROCESS_STATE and the program.
//! Read-only: trusted networks read without a token, others need a viewer
//! token (see [`super::metrics::Reader`]).

pub mod agent;
pub mod model;
pub mod render;

use std::sync::Arc;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use tokio::sync::watch;

pub use agent::Agent;
use agent::{BufferError, Observation, Sequences};
use model::{DeviceInfo, ErrorCode, HeaderInfo};

use super::metrics::Reader;
use super::{ApiError, AppState};

/// What the handlers need to build documents. Cheap to clone.
#[derive(Clone)]
pub struct MtConnect {
    pub agent: Arc<Agent>,
    pub device: DeviceInfo,
    pub buffer_size: u64,
    pub heartbeat_ms: u64,
}

impl MtConnect {
    pub fn new(settings: &crate::plant_settings::MtconnectSettings, now_ms: u64) -> MtConnect {
        MtConnect {
            agent: Arc::new(Agent::new(settings.buffer_size, now_ms)),
            device: DeviceInfo {
                uuid: settings.device_uuid.clone(),
                name: settings.device_name.clone(),
            },
            buffer_size: u64::from(settings.buffer_size),
            heartbeat_ms: settings.heartbeat_ms,
        }
    }

    fn header(&self) -> HeaderInfo {
        HeaderInfo {
            creation_time: render::timestamp(now_ms()),
            instance_id: self.agent.instance_id,
            device_model_change_time: render::timestamp(self.agent.started_ms),
            buffer_size: self.buffer_size,
        }
    }

    fn streams(&self, seq: &Sequences, obs: &[Observation], json: bool) -> (String, &'static str) {
        let header = self.header();
        if json {
            (
                render::streams_json(&header, seq, &self.device, obs).to_string(),
                JSON,
            )
        } else {
            (render::streams_xml(&header, seq, &self.device, obs), XML)
        }
    }

    fn error(&self, status: StatusCode, code: ErrorCode, message: &str, json: bool) -> Response {
        let header = self.header();
        let (body, ct) = if json {
            (
                serde_json::json!({"MTConnectError": {
                    "Header": {"creationTime": header.creation_time, "sender": "mendcell",
                        "instanceId": header.instance_id, "version": model::VERSION,
                        "bufferSize": header.buffer_size},
                    "Errors": [{"Error": {"errorCode": code.as_str(), "value": message}}],
                }})
                .to_string(),
                JSON,
            )
        } else {
            (model::error_xml(&header, code, message), XML)
        };
        (status, [(header::CONTENT_TYPE, ct)], body).into_response()
    }
}

/// Milliseconds since the Unix epoch, now.
pub fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

const XML: &str = "application/xml; charset=utf-8";
const JSON: &str = "application/json";
/// Largest `count` a sample may ask for.
const MAX_COUNT: u64 = 10_000;
/// Shortest streaming interval, ms; 0 means "as fast as data comes" and is
/// served at this pace so one client cannot spin the daemon.
const MIN_INTERVAL_MS: u64 = 10;

/// A request's parameters after checking.
struct Params {
    json: bool,
    pairs: Vec<(String, String)>,
}

impl Params {
    fn get(&self, key: &str) -> Option<&str> {
        self.pairs
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    fn number(&self, key: &str, mt: &MtConnect) -> Result<Option<u64>, Response> {
        match self.get(key) {
            None => Ok(None),
            Some(v) => v.trim().parse::<u64>().map(Some).map_err(|_| {
                mt.error(
                    StatusCode::BAD_REQUEST,
                    ErrorCode::InvalidRequest,
                    &format!("`{key}` must be a whole number 0 or more, not `{v}`"),
                    self.json,
                )
            }),
        }
    }
}

/// Checks access and the query; every failure is an MTConnectError document.
fn prepare(
    state: &AppState,
    reader: Result<Reader, ApiError>,
    headers: &HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
    allowed: &[&str],
) -> Result<Params, Response> {
    let mt = &state.plant.mtconnect;
    let accept_json = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.contains("application/json"));
    let pairs = match query {
        Ok(Query(pairs)) => pairs,
        Err(e) => {
            return Err(mt.error(
                StatusCode::BAD_REQUEST,
                ErrorCode::InvalidRequest,
                &e.body_text(),
                accept_json,
            ))
        }
    };
    let json = accept_json
        || pairs
            .iter()
            .any(|(k, v)| k == "format" && v.eq_ignore_ascii_case("json"));
    if let Err(e) = reader {
        let status = e.status;
        return Err(mt.error(status, ErrorCode::Unauthorized, &e.message, json));
    }
    for (k, v) in &pairs {
        if k == "format" {
            if !(v.eq_ignore_ascii_case("json") || v.eq_ignore_ascii_case("xml")) {
                return Err(mt.error(
                    StatusCode::BAD_REQUEST,
                    ErrorCode::InvalidRequest,
                    &format!("format must be xml or json, not `{v}`"),
                    json,
                ));
            }
        } else if k == "path" {
            return Err(mt.error(
                StatusCode::BAD_REQUEST,
                ErrorCode::Unsupported,
                "XPath filters (`path=`) are not supported by this agent; the device is small: fetch it whole",
                json,
            ));
        } else if !allowed.contains(&k.as_str()) {
            return Err(mt.error(
                StatusCode::BAD_REQUEST,
                ErrorCode::InvalidRequest,
                &format!(
                    "unknown parameter `{k}`; this request takes {}",
                    if allowed.is_empty() {
                        "only format".to_owned()
                    } else {
                        format!("{} and format", allowed.join(", "))
                    }
                ),
                json,
            ));
        }
    }
    Ok(Params { json, pairs })
}

fn document(body: String, content_type: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type)], body).into_response()
}

fn out_of_range(mt: &MtConnect, e: &BufferError, json: bool) -> Response {
    mt.error(
        StatusCode::BAD_REQUEST,
        ErrorCode::OutOfRange,
        &e.to_string(),
        json,
    )
}

/// The device model (MTConnectDevices).
#[utoipa::path(get, path = "/mtconnect/probe", tag = "mtconnect",
    params(("format" = Option<String>, Query, description = "xml (default) or json")),
    responses((status = 200, description = "MTConnectDevices document", content_type = "application/xml"),
        (status = 401, description = "not from a trusted network and no viewer token: MTConnectError UNAUTHORIZED")))]
pub async fn probe(
    State(state): State<AppState>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    let params = match prepare(&state, reader, &headers, query, &[]) {
        Ok(p) => p,
        Err(r) => return r,
    };
    let mt = &state.plant.mtconnect;
    let header = mt.header();
    if params.json {
        document(model::probe_json(&header, &mt.device).to_string(), JSON)
    } else {
        document(model::probe_xml(&header, &mt.device, 0), XML)
    }
}

/// `/mtconnect` alone answers the probe, as agents do.
#[utoipa::path(get, path = "/mtconnect", tag = "mtconnect",
    responses((status = 200, description = "MTConnectDevices document", content_type = "application/xml")))]
pub async fn root(
    state: State<AppState>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    probe(state, reader, headers, query).await
}

/// Assets (MTConnectAssets): none are published yet.
#[utoipa::path(get, path = "/mtconnect/assets", tag = "mtconnect",
    params(("format" = Option<String>, Query, description = "xml (default) or json")),
    responses((status = 200, description = "MTConnectAssets document", content_type = "application/xml")))]
pub async fn assets(
    State(state): State<AppState>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    let params = match prepare(
        &state,
        reader,
        &headers,
        query,
        &["type", "count", "removed"],
    ) {
        Ok(p) => p,
        Err(r) => return r,
    };
    let mt = &state.plant.mtconnect;
    let header = mt.header();
    if params.json {
        document(
            serde_json::json!({"MTConnectAssets": {
                "Header": {"creationTime": header.creation_time, "sender": "mendcell",
                    "instanceId": header.instance_id, "version": model::VERSION,
                    "deviceModelChangeTime": header.device_model_change_time,
                    "assetBufferSize": model::ASSET_BUFFER_SIZE, "assetCount": 0},
                "Assets": [],
            }})
            .to_string(),
            JSON,
        )
    } else {
        document(model::assets_xml(&header), XML)
    }
}

/// The latest value of every data item (or the values at sequence `at`).
#[utoipa::path(get, path = "/mtconnect/current", tag = "mtconnect",
    params(("at" = Option<u64>, Query, description = "values as of this sequence (in the buffer)"),
        ("interval" = Option<u64>, Query, description = "stream a document every interval ms (multipart/x-mixed-replace)"),
        ("format" = Option<String>, Query, description = "xml (default) or json")),
    responses((status = 200, description = "MTConnectStreams document", content_type = "application/xml"),
        (status = 400, description = "MTConnectError: OUT_OF_RANGE, INVALID_REQUEST")))]
pub async fn current(
    State(state): State<AppState>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    let params = match prepare(&state, reader, &headers, query, &["at", "interval"]) {
        Ok(p) => p,
        Err(r) => return r,
    };
    let mt = state.plant.mtconnect.clone();
    let (at, interval) = match (params.number("at", &mt), params.number("interval", &mt)) {
        (Ok(a), Ok(i)) => (a, i),
        (Err(r), _) | (_, Err(r)) => return r,
    };
    if at.is_some() && interval.is_some() {
        return mt.error(
            StatusCode::BAD_REQUEST,
            ErrorCode::InvalidRequest,
            "`at` and `interval` cannot be combined: stream the present, or ask for one past sequence",
            params.json,
        );
    }
    if let Some(interval) = interval {
        let stream = Streamer::new(&state, mt, Mode::Current, interval, None, params.json);
        return stream.response();
    }
    match mt.agent.current(at) {
        Ok((obs, seq)) => {
            let (body, ct) = mt.streams(&seq, &obs, params.json);
            document(body, ct)
        }
        Err(e) => out_of_range(&mt, &e, params.json),
    }
}

/// Observations in sequence order from `from`, at most `count`.
#[utoipa::path(get, path = "/mtconnect/sample", tag = "mtconnect",
    params(("from" = Option<u64>, Query, description = "first sequence (default: the oldest in the buffer)"),
        ("count" = Option<u64>, Query, description = "at most this many observations, 1 to 10000 (default 100)"),
        ("interval" = Option<u64>, Query, description = "stream: a document at most every interval ms (multipart/x-mixed-replace)"),
        ("heartbeat" = Option<u64>, Query, description = "streaming: an empty document after this many ms without data (default mtconnect.heartbeat_ms)"),
        ("format" = Option<String>, Query, description = "xml (default) or json")),
    responses((status = 200, description = "MTConnectStreams document, or a multipart stream of them", content_type = "application/xml"),
        (status = 400, description = "MTConnectError: OUT_OF_RANGE, INVALID_REQUEST")))]
pub async fn sample(
    State(state): State<AppState>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    let params = match prepare(
        &state,
        reader,
        &headers,
        query,
        &["from", "count", "interval", "heartbeat"],
    ) {
        Ok(p) => p,
        Err(r) => return r,
    };
    let mt = state.plant.mtconnect.clone();
    let mut values = [None; 4];
    for (slot, key) in ["from", "count", "interval", "heartbeat"]
        .iter()
        .enumerate()
    {
        match params.number(key, &mt) {
            Ok(v) => values[slot] = v,
            Err(r) => return r,
        }
    }
    let [from, count, interval, heartbeat] = values;
    let count = count.unwrap_or(100);
    if !(1..=MAX_COUNT).contains(&count) {
        return mt.error(
            StatusCode::BAD_REQUEST,
            ErrorCode::OutOfRange,
            &format!("`count` must be 1 to {MAX_COUNT}, not {count}"),
            params.json,
        );
    }
    if heartbeat.is_some_and(|h| !(10..=3_600_000).contains(&h)) {
        return mt.error(
            StatusCode::BAD_REQUEST,
            ErrorCode::OutOfRange,
            "`heartbeat` must be 10 ms to 1 hour",
            params.json,
        );
    }
    let count = usize::try_from(count).unwrap_or(100);
    if let Some(interval) = interval {
        // Check `from` now so a bad request is an error document, not a stream.
        if let Err(e) = mt.agent.sample(from, 1) {
            return out_of_range(&mt, &e, params.json);
        }
        let mut stream = Streamer::new(
            &state,
            mt,
            Mode::Sample { from, count },
            interval,
            heartbeat,
            params.json,
        );
        stream.next = from;
        return stream.response();
    }
    match mt.agent.sample(from, count) {
        Ok((obs, seq)) => {
            let (body, ct) = mt.streams(&seq, &obs, params.json);
            document(body, ct)
        }
        Err(e) => out_of_range(&mt, &e, params.json),
    }
}

#[derive(Clone, Copy)]
enum Mode {
    Current,
    Sample { from: Option<u64>, count: usize },
}

/// One streaming client (Part 1 §8.3.4 "Streaming").
struct Streamer {
    mt: MtConnect,
    mode: Mode,
    next: Option<u64>,
    interval: Duration,
    heartbeat: Duration,
    json: bool,
    boundary: String,
    changed: watch::Receiver<u64>,
    stopping: watch::Receiver<bool>,
    first: bool,
    done: bool,
}

impl Streamer {
    fn new(
        state: &AppState,
        mt: MtConnect,
        mode: Mode,
        interval_ms: u64,
        heartbeat_ms: Option<u64>,
        json: bool,
    ) -> Streamer {
        let mut random = [0u8; 16];
        // A fixed boundary would do too: documents never contain it.
        let _ = getrandom::fill(&mut random);
        let heartbeat = Duration::from_millis(heartbeat_ms.unwrap_or(mt.heartbeat_ms));
        let changed = mt.agent.subscribe();
        Streamer {
            mode,
            next: None,
            interval: Duration::from_millis(interval_ms.max(MIN_INTERVAL_MS)),
            heartbeat,
            json,
            boundary: crate::artifacts::hex(&random),
            changed,
            stopping: state.stopping.clone(),
            first: true,
            done: false,
            mt,
        }
    }

    fn part(&self, body: &str, content_type: &str) -> Bytes {
        Bytes::from(format!(
            "--{}\r\nContent-type: {content_type}\r\nContent-length: {}\r\n\r\n{body}\r\n",
            self.boundary,
            body.len()
        ))
    }

    /// Waits `d`; false when the daemon is stopping.
    async fn wait(&mut self, d: Duration) -> bool {
        if *self.stopping.borrow() {
            return false;
        }
        tokio::select! {
            _ = tokio::time::sleep(d) => true,
            _ = self.stopping.changed() => false,
        }
    }

    async fn next_part(&mut self) -> Option<Bytes> {
        if self.done {
            return None;
        }
        if !self.first && !self.wait(self.interval).await {
            return None;
        }
        self.first = false;
        let count = match self.mode {
            Mode::Current => {
                let (obs, seq) = self.mt.agent.current(None).ok()?;
                let (body, ct) = self.mt.streams(&seq, &obs, self.json);
                return Some(self.part(&body, ct));
            }
            Mode::Sample { count, from } => {
                if self.next.is_none() {
                    self.next = from;
                }
                count
            }
        };
        let deadline = tokio::time::Instant::now() + self.heartbeat;
        loop {
            self.changed.borrow_and_update();
            match self.mt.agent.sample(self.next, count) {
                Err(e) => {
                    // Fell out of the buffer: say so and end (Part 1 §8.3.4).
                    self.done = true;
                    let header = self.mt.header();
                    let body = model::error_xml(&header, ErrorCode::OutOfRange, &e.to_string());
                    return Some(self.part(&body, XML));
                }
                Ok((obs, seq)) => {
                    self.next = Some(seq.next);
                    if !obs.is_empty() || tokio::time::Instant::now() >= deadline {
                        let (body, ct) = self.mt.streams(&seq, &obs, self.json);
                        return Some(self.part(&body, ct));
                    }
                }
            }
            if *self.stopping.borrow() {
                return None;
            }
            tokio::select! {
                r = self.changed.changed() => if r.is_err() { return None },
                _ = tokio::time::sleep_until(deadline) => {},
                _ = self.stopping.changed() => return None,
            }
        }
    }

    fn response(self) -> Response {
        let content_type = format!("multipart/x-mixed-replace;boundary={}", self.boundary);
        let stream = futures_util::stream::unfold(self, |mut s| async move {
            s.next_part()
                .await
                .map(|b| (Ok::<Bytes, std::convert::Infallible>(b), s))
        });
        (
            [
                (header::CONTENT_TYPE, content_type),
                (header::CACHE_CONTROL, "no-store".to_owned()),
            ],
            Body::from_stream(stream),
        )
            .into_response()
    }
}

/// Answers `f` when `device` names this cell (its name or uuid), else
/// NO_DEVICE (Part 1 §8.2: `/{device}/probe` etc. address one device).
async fn for_device<F, Fut>(
    state: State<AppState>,
    device: &str,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
    reader: Result<Reader, ApiError>,
    f: F,
) -> Response
where
    F: FnOnce(
        State<AppState>,
        Result<Reader, ApiError>,
        HeaderMap,
        Result<Query<Vec<(String, String)>>, QueryRejection>,
    ) -> Fut,
    Fut: std::future::Future<Output = Response>,
{
    let mt = &state.plant.mtconnect;
    if device != mt.device.name && device != mt.device.uuid {
        let json = headers
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.contains("application/json"));
        if let Err(e) = reader {
            return mt.error(e.status, ErrorCode::Unauthorized, &e.message, json);
        }
        return mt.error(
            StatusCode::NOT_FOUND,
            ErrorCode::NoDevice,
            &format!(
                "no device `{device}`; this agent serves `{}` (uuid `{}`)",
                mt.device.name, mt.device.uuid
            ),
            json,
        );
    }
    f(state, reader, headers, query).await
}

/// The device model of one device (`/{device}/probe`).
#[utoipa::path(get, path = "/mtconnect/{device}/probe", tag = "mtconnect",
    params(("device" = String, Path, description = "the device's name or uuid")),
    responses((status = 200, description = "MTConnectDevices document", content_type = "application/xml"),
        (status = 404, description = "MTConnectError NO_DEVICE")))]
pub async fn device_probe(
    state: State<AppState>,
    Path(device): Path<String>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    for_device(state, &device, headers, query, reader, probe).await
}

/// `/current` of one device.
#[utoipa::path(get, path = "/mtconnect/{device}/current", tag = "mtconnect",
    params(("device" = String, Path, description = "the device's name or uuid")),
    responses((status = 200, description = "MTConnectStreams document", content_type = "application/xml"),
        (status = 404, description = "MTConnectError NO_DEVICE")))]
pub async fn device_current(
    state: State<AppState>,
    Path(device): Path<String>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    for_device(state, &device, headers, query, reader, current).await
}

/// `/sample` of one device.
#[utoipa::path(get, path = "/mtconnect/{device}/sample", tag = "mtconnect",
    params(("device" = String, Path, description = "the device's name or uuid")),
    responses((status = 200, description = "MTConnectStreams document", content_type = "application/xml"),
        (status = 404, description = "MTConnectError NO_DEVICE")))]
pub async fn device_sample(
    state: State<AppState>,
    Path(device): Path<String>,
    reader: Result<Reader, ApiError>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    for_device(state, &device, headers, query, reader, sample).await
}

//! The simulated scanner shim: an axum server on a loopback port serving the
//! shim's routes (PROTOCOLS.md "Scanner shim"), rendering the part on the
//! table at the table's current angles with `mend_geometry::synth::scan`
//! (ray casting against the part mesh, depth noise along the ray, dropout at
//! grazing angles, reflection outliers, the dark fixture plate in view).
//!
//! Two handles connect it to the rest of the simulated cell: [`SimTable`]
//! (the angles, set by the motion simulator or followed from a motion
//! status) and [`SimPart`] (the part's mesh, swapped worn → prepared →
//! repaired as the programs run, so a re-scan sees what was machined).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use axum::extract::State;
use axum::http::{HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tokio::sync::watch;

use crate::{MotionStatus, ScanRequest};
use mend_geometry::io::{write_ply, PlyWriteOptions};
use mend_geometry::synth::scan::{simulate_view, ScanScene, ScannerModel};
use mend_geometry::synth::{DamagedPart, SynthError};
use mend_geometry::TriMesh;

/// Device name the simulated shim reports.
pub const SIM_DEVICE: &str = "PhoXi-sim";

/// Reads the simulated table's angles (a, b) in degrees where the motion
/// simulator has them now.
pub type TableReader = Arc<dyn Fn() -> (f64, f64) + Send + Sync>;

/// The table's current angles (a yaw, b pitch), degrees: set by hand, or
/// read live from the motion simulator.
#[derive(Clone, Default)]
pub struct SimTable {
    angles: Arc<Mutex<(f64, f64)>>,
    live: Arc<RwLock<Option<TableReader>>>,
}

impl std::fmt::Debug for SimTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimTable")
            .field("angles", &self.get())
            .finish()
    }
}

impl SimTable {
    pub fn set(&self, alpha_deg: f64, beta_deg: f64) {
        *self.angles.lock().unwrap_or_else(|e| e.into_inner()) = (alpha_deg, beta_deg);
    }

    pub fn get(&self) -> (f64, f64) {
        let live = self.live.read().unwrap_or_else(|e| e.into_inner()).clone();
        match live {
            Some(read) => read(),
            None => *self.angles.lock().unwrap_or_else(|e| e.into_inner()),
        }
    }

    /// Renders at the angles `read` gives at the moment of each frame. A
    /// followed motion status lags the simulator by up to a poll period,
    /// so a frame triggered right after a table move was rendered at the
    /// previous view's angles; the simulator's own axes are the table.
    pub fn read_live(&self, read: TableReader) {
        *self.live.write().unwrap_or_else(|e| e.into_inner()) = Some(read);
    }

    /// Keeps the angles equal to A and B of a motion status until the
    /// sender is dropped.
    pub fn follow(&self, mut motion: watch::Receiver<MotionStatus>) -> tokio::task::JoinHandle<()> {
        let table = self.clone();
        tokio::spawn(async move {
            loop {
                let p = motion.borrow_and_update().position;
                table.set(p.a, p.b);
                if motion.changed().await.is_err() {
                    return;
                }
            }
        })
    }
}

/// The part on the table (and its pose, the scanner's pose, the plate).
#[derive(Debug, Clone)]
pub struct SimPart(Arc<RwLock<Arc<ScanScene>>>);

impl SimPart {
    pub fn new(scene: ScanScene) -> SimPart {
        SimPart(Arc::new(RwLock::new(Arc::new(scene))))
    }

    pub fn scene(&self) -> Arc<ScanScene> {
        self.0.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Replaces the part, keeping its pose on the table.
    pub fn set_part(&self, part: DamagedPart) {
        let mut guard = self.0.write().unwrap_or_else(|e| e.into_inner());
        let mut scene = ScanScene::clone(&guard);
        scene.part = part;
        *guard = Arc::new(scene);
    }

    /// Replaces the whole scene (a new part and its pose on the table).
    pub fn set_scene(&self, scene: ScanScene) {
        *self.0.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(scene);
    }

    /// Replaces the part by a closed mesh in the part's frame (the prepared
    /// or repaired part), keeping its pose.
    pub fn set_mesh(&self, mesh: TriMesh) -> Result<(), SynthError> {
        self.set_part(DamagedPart::new(mesh, Vec::new())?);
        Ok(())
    }
}

/// A fault to inject into the simulated shim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ShimFault {
    #[default]
    None,
    /// PhoXi Control lost the device: `503`.
    NotConnected,
    /// The frame never came: `504` after the request's timeout.
    Timeout,
    /// TriggerFrame failed with this PhoXi code: `500`.
    PhoxiError(i32),
    /// The shim accepts the request and never answers.
    Hang,
}

/// Everything the simulated shim serves from.
#[derive(Clone)]
pub struct SimShimState {
    pub table: SimTable,
    pub part: SimPart,
    pub model: ScannerModel,
    fault: Arc<Mutex<ShimFault>>,
    frames: Arc<AtomicU64>,
    seed: u64,
}

impl SimShimState {
    pub fn new(table: SimTable, part: SimPart, model: ScannerModel, seed: u64) -> SimShimState {
        SimShimState {
            table,
            part,
            model,
            fault: Arc::default(),
            frames: Arc::default(),
            seed,
        }
    }

    pub fn set_fault(&self, fault: ShimFault) {
        *self.fault.lock().unwrap_or_else(|e| e.into_inner()) = fault;
    }

    fn fault(&self) -> ShimFault {
        *self.fault.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl SimShimState {
    /// The simulated shim of `[scanner]` (its noise, frame size and seed)
    /// looking at `scene`, with the table at home.
    pub fn from_settings(settings: &super::ScannerSettings, scene: ScanScene) -> SimShimState {
        SimShimState::new(
            SimTable::default(),
            SimPart::new(scene),
            settings.sim_model(),
            settings.sim_seed,
        )
    }
}

/// The shim's routes.
pub fn router(state: SimShimState) -> Router {
    Router::new()
        .route("/health", get(health))
        .route("/scan", post(scan))
        .with_state(state)
}

/// A running simulated shim on a loopback port; dropping it stops it.
pub struct SimShim {
    pub addr: SocketAddr,
    pub state: SimShimState,
    task: tokio::task::AbortHandle,
}

impl Drop for SimShim {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl SimShim {
    /// Serves `state` on `127.0.0.1` at a free port.
    pub async fn spawn(state: SimShimState) -> std::io::Result<SimShim> {
        let listener = tokio::net::TcpListener::bind(("127.0.0.1", 0)).await?;
        SimShim::serve(listener, router(state.clone()), state)
    }

    /// Serves `state` on `listener` with the shim's routes and `extra`
    /// (the `/sim/…` extension of `mendcell sim`).
    pub fn serve_with(
        listener: tokio::net::TcpListener,
        state: SimShimState,
        extra: Router,
    ) -> std::io::Result<SimShim> {
        SimShim::serve(listener, router(state.clone()).merge(extra), state)
    }

    fn serve(
        listener: tokio::net::TcpListener,
        app: Router,
        state: SimShimState,
    ) -> std::io::Result<SimShim> {
        let addr = listener.local_addr()?;
        let task = tokio::spawn(async move {
            if let Err(e) = axum::serve(listener, app).await {
                tracing::error!("simulated scanner shim stopped: {e}");
            }
        });
        Ok(SimShim {
            addr,
            state,
            task: task.abort_handle(),
        })
    }

    /// The base URL for [`super::client::ShimClient`].
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

/// What a separate simulator process does when the daemon reports the job's
/// part and the programs' results (the `/sim/…` extension routes). The
/// in-process simulator calls the same operations directly.
pub trait WorldControl: Send + Sync + 'static {
    /// The job's nominal, in its CAD frame: clamp a worn copy of it.
    fn load_nominal(&self, nominal: TriMesh) -> Result<(), String>;
    /// What a program left on the table, in F0 with the table at home.
    fn show_result(&self, mesh_in_machine: TriMesh) -> Result<(), String>;
}

/// Largest mesh the extension routes accept, bytes (a binary STL of ~5
/// million triangles).
pub const MAX_SIM_MESH_BYTES: usize = 256 << 20;

/// The simulator extension (not part of PROTOCOLS.md's shim; only
/// `mendcell sim` serves it, and the daemon calls it only with
/// `[scanner] sim_world = true`):
/// - `PUT /sim/part`, body a binary or ASCII STL of the job's nominal in its
///   CAD frame: the simulator clamps a worn copy (`[sim]` damage) on the plate.
/// - `PUT /sim/result`, body an STL in F0 with the table at home: what the
///   last program made (the prepared or the repaired part); the simulator
///   shows it, distorted by the `[sim]` faults.
///
/// Both answer `204`, or `400 {"error": …}` for a body that is not a closed
/// STL mesh.
pub fn world_router(control: Arc<dyn WorldControl>) -> Router {
    Router::new()
        .route("/sim/part", axum::routing::put(put_part))
        .route("/sim/result", axum::routing::put(put_result))
        .layer(axum::extract::DefaultBodyLimit::max(MAX_SIM_MESH_BYTES))
        .with_state(control)
}

fn mesh_body(body: &[u8], what: &str) -> Result<TriMesh, Response> {
    // Bit-identical corners only: the daemon wrote this STL from one mesh.
    mend_geometry::io::parse_stl(body, what, 0.0)
        .map(|stl| stl.mesh)
        .map_err(|e| error(StatusCode::BAD_REQUEST, &e.to_string(), None))
}

async fn put_part(
    State(control): State<Arc<dyn WorldControl>>,
    body: axum::body::Bytes,
) -> Response {
    let result = tokio::task::spawn_blocking(move || {
        let mesh = mesh_body(&body, "PUT /sim/part")?;
        control
            .load_nominal(mesh)
            .map_err(|e| error(StatusCode::BAD_REQUEST, &e, None))
    })
    .await;
    world_reply(result)
}

async fn put_result(
    State(control): State<Arc<dyn WorldControl>>,
    body: axum::body::Bytes,
) -> Response {
    let result = tokio::task::spawn_blocking(move || {
        let mesh = mesh_body(&body, "PUT /sim/result")?;
        control
            .show_result(mesh)
            .map_err(|e| error(StatusCode::BAD_REQUEST, &e, None))
    })
    .await;
    world_reply(result)
}

fn world_reply(result: Result<Result<(), Response>, tokio::task::JoinError>) -> Response {
    match result {
        Ok(Ok(())) => StatusCode::NO_CONTENT.into_response(),
        Ok(Err(response)) => response,
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, &e.to_string(), None),
    }
}

async fn health(State(state): State<SimShimState>) -> Json<serde_json::Value> {
    let connected = state.fault() != ShimFault::NotConnected;
    Json(serde_json::json!({
        "phoxi_control": true,
        "device": SIM_DEVICE,
        "connected": connected,
    }))
}

fn error(status: StatusCode, message: &str, code: Option<i32>) -> Response {
    (
        status,
        Json(serde_json::json!({ "error": message, "phoxi_code": code })),
    )
        .into_response()
}

async fn scan(State(state): State<SimShimState>, Json(request): Json<ScanRequest>) -> Response {
    match state.fault() {
        ShimFault::None => {}
        ShimFault::NotConnected => {
            return error(StatusCode::SERVICE_UNAVAILABLE, "PhoXi not connected", None)
        }
        ShimFault::Timeout => {
            tokio::time::sleep(std::time::Duration::from_millis(request.timeout_ms)).await;
            return error(
                StatusCode::GATEWAY_TIMEOUT,
                "GetSpecificFrame timed out",
                None,
            );
        }
        ShimFault::PhoxiError(code) => {
            return error(
                StatusCode::INTERNAL_SERVER_ERROR,
                "TriggerFrame failed",
                Some(code),
            )
        }
        ShimFault::Hang => std::future::pending::<()>().await,
    }
    if !(request.exposure_ms.is_finite() && request.exposure_ms > 0.0) {
        return error(StatusCode::BAD_REQUEST, "exposure_ms must be > 0", None);
    }
    let index = state.frames.fetch_add(1, Ordering::Relaxed);
    let (alpha, beta) = state.table.get();
    let scene = state.part.scene();
    let model = state.model;
    let seed = state.seed.wrapping_add(index);
    let rendered = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, String> {
        let view = simulate_view(&scene, &model, alpha, beta, seed).map_err(|e| e.to_string())?;
        let mut ply = Vec::new();
        let options = PlyWriteOptions {
            comments: vec![format!("simulated frame {index} at a={alpha} b={beta}")],
            ..PlyWriteOptions::default()
        };
        write_ply(&mut ply, &view.cloud_in_scanner, &[], &options, "frame")
            .map_err(|e| e.to_string())?;
        Ok(ply)
    })
    .await;
    let ply = match rendered {
        Ok(Ok(ply)) => ply,
        Ok(Err(e)) => return error(StatusCode::INTERNAL_SERVER_ERROR, &e, Some(-1)),
        Err(e) => return error(StatusCode::INTERNAL_SERVER_ERROR, &e.to_string(), Some(-1)),
    };
    let capture_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0);
    let info = serde_json::json!({
        "frame_index": index,
        "capture_time_ms": capture_ms,
        "alpha_deg": alpha,
        "beta_deg": beta,
    });
    let mut response = (StatusCode::OK, ply).into_response();
    if let Ok(v) = HeaderValue::from_str(&info.to_string()) {
        response.headers_mut().insert("x-frame-info", v);
    }
    response.headers_mut().insert(
        axum::http::header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    response
}

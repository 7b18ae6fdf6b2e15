//! `mendcell sim`: the simulated cell as its own process, so the
//! daemon can be pointed at it exactly as at hardware.
//!
//! - the motion controller: the KFLOP (or grbl) simulator on a pty, linked
//!   at `DIR/kflop` (or `DIR/grbl`) as udev links `/dev/kflop`;
//! - the PTA bridge: the bridge simulator (the firmware's protocol and its
//!   300 ms watchdog) on a pty, linked at `DIR/pta_bridge`;
//! - the scanner shim: HTTP on a loopback port, rendering the part on the
//!   table at the angles the motion simulator is at when the frame is taken,
//!   plus the `/sim/part` and `/sim/result` extension through which a daemon
//!   with `[scanner] sim_world = true` tells it which part a job clamps and
//!   what each program made of it.
//!
//! It prints the device paths, the URL and the config.toml keys that point a
//! daemon at them, then runs until SIGINT or SIGTERM. The links keep their
//! names across restarts (same `--dir`), and `--scanner-bind` can pin the
//! port, so a daemon left running reconnects when the simulator comes back,
//! as it does when a USB cable is plugged in again.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;

use crate::config::Settings;
use mend_cell::motion::settings::Controller;
use mend_cell::motion::{grbl_sim, kflop_sim, SimController};
use mend_cell::runtime::starting_scene;
use mend_cell::scanner::sim::{world_router, SimShim, SimShimState, SimTable};
use mend_cell::torch::sim::BridgeSim;
use mend_cell::transport::SimPty;
use mend_cell::world::LocalWorld;

/// `mendcell sim` arguments.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Directory for the device links (kflop or grbl, pta_bridge).
    /// Default: `<server.data_dir>/sim`.
    #[arg(long, value_name = "DIR")]
    pub dir: Option<PathBuf>,
    /// Address of the simulated scanner shim. Default 127.0.0.1:0 (a free
    /// port); give a fixed one (e.g. 127.0.0.1:8650) to keep the URL across
    /// restarts.
    #[arg(long, value_name = "ADDR:PORT", default_value = "127.0.0.1:0")]
    pub scanner_bind: String,
    /// The simulated bridge's heartbeat watchdog, ms. Default: [torch]
    /// sim_watchdog_ms (300, the firmware's).
    #[arg(long, value_name = "MS")]
    pub bridge_watchdog_ms: Option<u64>,
}

/// The pty a simulated bridge serves: its master is the bridge's line, and
/// its own slave handle stays open so a daemon may close and reopen the
/// port (see [`SimPty`]).
struct PtyLine(SimPty);

impl tokio::io::AsyncRead for PtyLine {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().0.master).poll_read(cx, buf)
    }
}

impl tokio::io::AsyncWrite for PtyLine {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().0.master).poll_write(cx, buf)
    }
    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().0.master).poll_flush(cx)
    }
    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().0.master).poll_shutdown(cx)
    }
}

/// Removes a device link when the simulator stops.
struct LinkGuard(PathBuf);

impl Drop for LinkGuard {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// A running simulated cell.
pub struct SimCell {
    pub controller: Controller,
    /// The link a daemon opens as `[motion] device`.
    pub motion_link: PathBuf,
    /// The link a daemon opens as `[torch] device`.
    pub bridge_link: PathBuf,
    /// `[scanner] url`.
    pub scanner_url: String,
    _keep: Vec<Box<dyn std::any::Any + Send + Sync>>,
}

fn absolute(path: &Path) -> anyhow::Result<PathBuf> {
    if path.is_absolute() {
        return Ok(path.to_owned());
    }
    Ok(std::env::current_dir()
        .context("cannot read the working directory")?
        .join(path))
}

/// Starts every simulated device of `settings` with links in `dir`. Needs a
/// Tokio runtime.
pub async fn start(settings: &Settings, args: &SimArgs, dir: &Path) -> anyhow::Result<SimCell> {
    settings.motion.check().map_err(anyhow::Error::msg)?;
    settings.sim.check().map_err(anyhow::Error::msg)?;
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the link directory {}", dir.display()))?;
    let dir = absolute(dir)?;
    let mut keep: Vec<Box<dyn std::any::Any + Send + Sync>> = Vec::new();

    // The protocol follows the config: a config already pointed at this
    // simulator (kind = "kflop" / "grbl") gets the controller it names.
    let controller = settings.motion.protocol();
    let motion_link = dir.join(match controller {
        Controller::Kflop => "kflop",
        Controller::Grbl => "grbl",
    });
    let motion = match controller {
        Controller::Kflop => {
            kflop_sim::start(&settings.motion, &motion_link).map(SimController::Kflop)
        }
        Controller::Grbl => {
            grbl_sim::start(&settings.motion, &motion_link).map(SimController::Grbl)
        }
    }
    .with_context(|| {
        format!(
            "cannot start the motion simulator at {}",
            motion_link.display()
        )
    })?;
    // The shim renders the table where this process's motion simulator has
    // it at the moment of each frame.
    let angles = SimTable::default();
    angles.read_live(motion.table_reader());
    keep.push(Box::new(motion));

    let bridge_link = dir.join("pta_bridge");
    let pty = SimPty::open().context("cannot open a pty for the PTA bridge simulator")?;
    pty.link_at(&bridge_link)
        .with_context(|| format!("cannot link {}", bridge_link.display()))?;
    keep.push(Box::new(LinkGuard(bridge_link.clone())));
    keep.push(Box::new(BridgeSim::spawn_with_watchdog(
        PtyLine(pty),
        Duration::from_millis(
            args.bridge_watchdog_ms
                .unwrap_or(settings.torch.sim_watchdog_ms)
                .max(1),
        ),
    )));

    let scene = starting_scene();
    let mut state = SimShimState::from_settings(&settings.scanner, scene);
    state.table = angles;
    let world = Arc::new(LocalWorld::new(state.part.clone(), settings.sim.clone()));
    let listener = tokio::net::TcpListener::bind(&args.scanner_bind)
        .await
        .with_context(|| {
            format!(
                "cannot listen on --scanner-bind {} (in use? give another port, or 127.0.0.1:0)",
                args.scanner_bind
            )
        })?;
    let shim = SimShim::serve_with(listener, state, world_router(world))
        .context("cannot serve the simulated scanner shim")?;
    let scanner_url = shim.url();
    keep.push(Box::new(shim));
    Ok(SimCell {
        controller,
        motion_link,
        bridge_link,
        scanner_url,
        _keep: keep,
    })
}

impl SimCell {
    /// The config.toml keys that point a daemon at this simulator.
    pub fn config_snippet(&self) -> String {
        let kind = match self.controller {
            Controller::Kflop => "kflop",
            Controller::Grbl => "grbl",
        };
        let quote = |p: &Path| toml_string(&p.to_string_lossy());
        format!(
            "[motion]\nkind = \"{kind}\"\ndevice = {}\n\n[torch]\nkind = \"bridge\"\ndevice = {}\n\n\
             [scanner]\nkind = \"http\"\nurl = {}\nsim_world = true\n",
            quote(&self.motion_link),
            quote(&self.bridge_link),
            toml_string(&self.scanner_url),
        )
    }
}

/// A TOML basic string.
fn toml_string(s: &str) -> String {
    toml::Value::String(s.to_owned()).to_string()
}

/// Marks the config snippet in the output (scripts and tests cut it out).
pub const SNIPPET_BEGIN: &str = "# --- config.toml for the daemon ---";
pub const SNIPPET_END: &str = "# --- end ---";

fn link_target(link: &Path) -> String {
    std::fs::read_link(link)
        .map(|t| t.display().to_string())
        .unwrap_or_else(|_| "?".into())
}

/// Runs `mendcell sim` until SIGINT or SIGTERM.
pub fn run(settings: &Settings, args: &SimArgs, out: &mut dyn Write) -> anyhow::Result<()> {
    let _ = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let dir = args
        .dir
        .clone()
        .unwrap_or_else(|| settings.server.data_dir.join("sim"));
    runtime.block_on(async {
        let cell = start(settings, args, &dir).await?;
        let shutdown = crate::app::shutdown_signal();
        let kind = match cell.controller {
            Controller::Kflop => "KFLOP",
            Controller::Grbl => "grbl",
        };
        let text = format!(
            "mendcell sim: simulated cell running (motion time scale {}x)\n\
             motion ({kind}): {} -> {}\n\
             PTA bridge: {} -> {}\n\
             scanner shim: {}\n\
             Point the daemon at it with these keys in its config.toml (the other keys of\n\
             [motion] and [torch] should match this simulator's config):\n\
             {SNIPPET_BEGIN}\n{}{SNIPPET_END}\n\
             Ctrl-C or SIGTERM stops it.\n",
            settings.motion.time_scale,
            cell.motion_link.display(),
            link_target(&cell.motion_link),
            cell.bridge_link.display(),
            link_target(&cell.bridge_link),
            cell.scanner_url,
            cell.config_snippet(),
        );
        out.write_all(text.as_bytes())?;
        out.flush()?;
        shutdown.await;
        drop(cell);
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mend_cell::motion::settings::MotionKind;

    #[test]
    fn the_snippet_points_a_daemon_at_the_simulator() {
        let cell = SimCell {
            controller: Controller::Kflop,
            motion_link: PathBuf::from("/run/sim dir/kflop"),
            bridge_link: PathBuf::from("/run/sim dir/pta_bridge"),
            scanner_url: "http://127.0.0.1:41234".into(),
            _keep: Vec::new(),
        };
        let settings = Settings::from_toml(&cell.config_snippet(), Path::new("snippet.toml"))
            .expect("the snippet is a valid config");
        assert_eq!(settings.motion.kind, MotionKind::Kflop);
        assert_eq!(settings.motion.device, "/run/sim dir/kflop");
        assert_eq!(settings.torch.kind, mend_cell::torch::TorchKind::Bridge);
        assert_eq!(settings.torch.device, "/run/sim dir/pta_bridge");
        assert_eq!(settings.scanner.kind, mend_cell::scanner::ScannerKind::Http);
        assert_eq!(settings.scanner.url, "http://127.0.0.1:41234");
        assert!(settings.scanner.sim_world);
    }
}

//! `mendcell serve`, `mendcell token create`, `mendcell user add`.

use std::io::{BufRead, Write};
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;

use crate::app::{shutdown_signal, Application};
use crate::auth::{hash_password, new_secret, Role};
use crate::config::Settings;
use crate::executor::CellExecutor;
use crate::store::Store;
use mend_cell::runtime::CellRuntime;

pub(crate) fn apply_overrides(
    settings: &mut Settings,
    bind: Option<String>,
    data_dir: Option<PathBuf>,
) {
    if let Some(bind) = bind {
        settings.server.bind = bind;
    }
    if let Some(dir) = data_dir {
        settings.server.data_dir = dir;
    }
}

pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

/// Logs to stderr: for people on a terminal, one JSON object per line
/// otherwise (journald, a log shipper), with the span fields, so a plant's
/// log pipeline can index job ids and devices without parsing prose.
fn init_logging() {
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false);
    let _ = if std::io::stderr().is_terminal() {
        builder.try_init()
    } else {
        builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .try_init()
    };
}

/// The daemon with its cell: devices from config.toml (simulated by
/// default), latched until an operator resets the cell.
pub async fn start_daemon(settings: Settings) -> anyhow::Result<Application> {
    let (events, _) = tokio::sync::broadcast::channel(crate::app::EVENT_CAPACITY);
    let run_dir = settings.server.data_dir.join("run");
    let cell = Arc::new(
        CellRuntime::start(
            &settings.cell_sections(),
            crate::events::cell_sink(&events),
            &run_dir,
        )
        .await
        .context(
            "cannot start the cell's devices; check [motion], [torch], [scanner] in config.toml",
        )?,
    );
    let executor = Arc::new(CellExecutor::new(Arc::new(settings.clone()), cell.clone()));
    let app = Application::build_with_cell(settings, executor, events, Some(cell.clone()))
        .await
        .context("cannot start the daemon")?;
    // The newest stored calibration merges every scan from now on.
    match app.runner().store().latest_calibration().await {
        Ok(Some(record)) if !cell.simulated_calibration() => {
            let calibration = record
                .calibration()
                .map_err(anyhow::Error::msg)
                .context("the newest stored calibration is unreadable; POST a new one to /api/v1/cell/calibration")?;
            cell.use_calibration(calibration)
                .map_err(anyhow::Error::msg)?;
        }
        Ok(_) => {
            if !cell.simulated_calibration() {
                tracing::warn!(
                    "scanner: no stored calibration; merging with [table] and the default scanner pose \
                     (calibration version \"uncalibrated\") until one is POSTed to /api/v1/cell/calibration"
                );
            }
        }
        Err(e) => return Err(anyhow::Error::new(e).context("cannot read the stored calibration")),
    }
    Ok(app)
}

/// Runs the daemon until Ctrl-C or SIGTERM.
pub fn serve(
    mut settings: Settings,
    bind: Option<String>,
    data_dir: Option<PathBuf>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    apply_overrides(&mut settings, bind, data_dir);
    init_logging();
    runtime()?.block_on(async {
        let app = start_daemon(settings).await?;
        // Before the line below: a SIGTERM right after it stops gracefully.
        let shutdown = shutdown_signal();
        // Tests and scripts read this line to find the port.
        writeln!(out, "mendcell listening on http://{}", app.addr())?;
        out.flush()?;
        app.run_until_stopped(shutdown)
            .await
            .context("the daemon stopped with an error")
    })
}

pub(crate) async fn open_store(settings: &Settings) -> anyhow::Result<Store> {
    std::fs::create_dir_all(&settings.server.data_dir).with_context(|| {
        format!(
            "cannot create the data directory {}",
            settings.server.data_dir.display()
        )
    })?;
    Ok(Store::open(&settings.database.url, &settings.server.data_dir).await?)
}

/// Creates an API token and prints it once.
pub fn token_create(
    mut settings: Settings,
    role: &str,
    name: &str,
    data_dir: Option<PathBuf>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    apply_overrides(&mut settings, None, data_dir);
    let role: Role = role.parse()?;
    anyhow::ensure!(!name.trim().is_empty(), "--name must not be empty");
    runtime()?.block_on(async {
        let store = open_store(&settings).await?;
        let (secret, hash) = new_secret()?;
        store.add_token(name, role.as_str(), &hash).await?;
        store.close().await;
        writeln!(out, "{secret}")?;
        Ok(())
    })
}

/// Adds a user; the password is the first line of stdin.
pub fn user_add(
    mut settings: Settings,
    role: &str,
    name: &str,
    data_dir: Option<PathBuf>,
    input: &mut dyn BufRead,
) -> anyhow::Result<()> {
    apply_overrides(&mut settings, None, data_dir);
    let role: Role = role.parse()?;
    anyhow::ensure!(!name.trim().is_empty(), "--name must not be empty");
    let mut password = String::new();
    input
        .read_line(&mut password)
        .context("cannot read the password from stdin")?;
    let password = password.trim_end_matches(['\r', '\n']);
    let hash = hash_password(password)?;
    runtime()?.block_on(async {
        let store = open_store(&settings).await?;
        store.add_user(name, role.as_str(), &hash).await?;
        store.close().await;
        Ok(())
    })
}

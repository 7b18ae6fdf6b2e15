//! `mendcell user remove` and `mendcell user passwd`: the same as the admin
//! API's `DELETE /api/v1/admin/users/{name}` and
//! `PUT /api/v1/admin/users/{name}/password`, for a shell on the cell's PC.
//! Both end the user's sessions.

use std::io::BufRead;
use std::path::PathBuf;

use anyhow::Context;

use super::serve::{apply_overrides, open_store, runtime};
use crate::auth::hash_password;
use crate::config::Settings;

/// Removes the user `name`; an error when there is none.
pub fn user_remove(
    mut settings: Settings,
    name: &str,
    data_dir: Option<PathBuf>,
) -> anyhow::Result<()> {
    apply_overrides(&mut settings, None, data_dir);
    runtime()?.block_on(async {
        let store = open_store(&settings).await?;
        let removed = store.remove_user(name).await;
        store.close().await;
        anyhow::ensure!(
            removed?,
            "there is no user named `{name}`; an admin lists the users at GET /api/v1/admin/users"
        );
        Ok(())
    })
}

/// Sets the password of `name` from the first line of `input`.
pub fn user_passwd(
    mut settings: Settings,
    name: &str,
    data_dir: Option<PathBuf>,
    input: &mut dyn BufRead,
) -> anyhow::Result<()> {
    apply_overrides(&mut settings, None, data_dir);
    let mut password = String::new();
    input
        .read_line(&mut password)
        .context("cannot read the new password from stdin")?;
    let hash = hash_password(password.trim_end_matches(['\r', '\n']))?;
    runtime()?.block_on(async {
        let store = open_store(&settings).await?;
        let changed = store.set_password(name, &hash).await;
        store.close().await;
        anyhow::ensure!(
            changed?,
            "there is no user named `{name}`; add one with `mendcell user add`"
        );
        Ok(())
    })
}

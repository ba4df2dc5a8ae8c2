//! The vehicle's config and CAN interface as the commands take them
//! (`--config`, `--dbc`, `--mapping`; the embedded defaults without them),
//! shared by `run`, `replay` and `sim`. Start-up file I/O only.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use statedrive::control::config::{MAX_CONFIG_BYTES, VehicleConfig};
use statedrive::files;
use statedrive_can::database::{Database, MAX_DBC_BYTES};
use statedrive_can::mapping::{MAX_MAPPING_BYTES, VehicleMapping};

/// The vehicle's config and CAN interface, shared by `run`, `replay` and `sim`.
#[derive(clap::Args)]
pub struct VehicleArgs {
    /// Vehicle config (TOML); default: the documented defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// DBC of the vehicle; default: the embedded statedrive.dbc.
    #[arg(long, requires = "mapping")]
    pub dbc: Option<PathBuf>,
    /// Mapping file for that DBC; default: the embedded statedrive mapping.
    #[arg(long, requires = "dbc")]
    pub mapping: Option<PathBuf>,
}

impl VehicleArgs {
    /// The config, DBC and mapping these arguments name (or the defaults).
    pub fn load(&self) -> Result<(VehicleConfig, Database, VehicleMapping)> {
        let cfg = load_config(self.config.as_deref())?;
        let (db, map) = load_interface(self.dbc.as_deref(), self.mapping.as_deref())?;
        // The DBC's cycle times and the config together give the timeouts.
        statedrive::io::can::check_interface(&db, &map, &cfg.timeouts)?;
        Ok((cfg, db, map))
    }
}

fn load_interface(
    dbc: Option<&Path>,
    mapping: Option<&Path>,
) -> Result<(Database, VehicleMapping)> {
    let name = dbc.map_or("embedded statedrive.dbc".into(), |p| {
        p.display().to_string()
    });
    let db = match dbc {
        Some(p) => Database::parse_bytes(&files::read(p, MAX_DBC_BYTES as u64)?),
        None => Database::parse(statedrive_can::STATEDRIVE_DBC),
    }
    .with_context(|| name.clone())?;
    warn_skipped(&name, &db);
    let map_text = match mapping {
        Some(p) => files::read_to_string(p, MAX_MAPPING_BYTES as u64)?,
        None => statedrive_can::STATEDRIVE_MAPPING.to_string(),
    };
    let map = VehicleMapping::parse(&map_text, &db).with_context(|| {
        mapping.map_or("embedded mappings/statedrive.toml".into(), |p| {
            p.display().to_string()
        })
    })?;
    Ok((db, map))
}

/// Whether any message the runtime reads or writes is CAN FD: then the bus
/// is opened for FD (and its MTU checked at start).
pub fn uses_can_fd(db: &Database, map: &VehicleMapping) -> bool {
    map.rx_messages()
        .into_iter()
        .chain([map.drive_message(), map.status_message()])
        .any(|mi| db.messages()[mi].fd)
}

/// Open `iface`, for CAN FD when the vehicle interface needs it.
pub fn open_bus(
    db: &Database,
    map: &VehicleMapping,
    iface: &str,
    filters: &[(u32, bool)],
    write_timeout: std::time::Duration,
) -> Result<statedrive::io::bus::SocketCanBus> {
    use statedrive::io::bus::SocketCanBus;
    Ok(if uses_can_fd(db, map) {
        SocketCanBus::open_fd(iface, filters, write_timeout)?
    } else {
        SocketCanBus::open(iface, filters, write_timeout)?
    })
}

/// One warning per message the DBC holds but the codec left out (a mapping
/// that binds one is refused, naming it).
pub fn warn_skipped(name: &str, db: &Database) {
    for s in db.skipped() {
        log::warn!("{name}: {s} ({}): left out", s.reason.name());
    }
    for n in db.notes() {
        log::warn!("{name}: {n}");
    }
}

fn load_config(path: Option<&Path>) -> Result<VehicleConfig> {
    match path {
        None => Ok(VehicleConfig::default()),
        Some(p) => {
            let text = files::read_to_string(p, MAX_CONFIG_BYTES as u64)?;
            VehicleConfig::parse(&text).with_context(|| p.display().to_string())
        }
    }
}

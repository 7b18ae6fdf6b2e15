//! The cell's MTConnect device model (MTConnect 2.4, Part 2 "Device
//! Information Model") and the probe document built from it.
//!
//! ```text
//! Device cell            AVAILABILITY, ASSET_CHANGED, ASSET_REMOVED
//! ├─ Axes                (the gantry and the rotary table)
//! │  ├─ Linear X Y Z     POSITION ACTUAL (mm)
//! │  ├─ Rotary A B       ANGLE ACTUAL (deg): Part 2 reports rotary axis
//! │  │                   positions as ANGLE; POSITION is a length in mm
//! │  └─ Rotary S         ROTARY_VELOCITY ACTUAL (rpm), ROTARY_MODE SPINDLE
//! ├─ Controller          EMERGENCY_STOP, COMMUNICATIONS and SYSTEM conditions
//! │  └─ Path             EXECUTION, CONTROLLER_MODE, PROGRAM, LINE_NUMBER,
//! │                      PATH_FEEDRATE, PROCESS_OCCURRENCE_ID (job id),
//! │                      PROCESS_STATE (the job's state)
//! └─ Auxiliaries
//!    ├─ Deposition       the PTA torch: AVAILABILITY, AMPERAGE_DC and FLOW
//!    │                   COMMANDED (set-points), POWER_STATE arc / pilot,
//!    │                   VALVE_STATE powder gas, SYSTEM condition (watchdog)
//!    └─ Sensor           the scanner: AVAILABILITY
//! ```

/// MTConnect version the documents follow.
pub const VERSION: &str = "2.4.0.0";
/// Schema version in namespaces.
pub const SCHEMA: &str = "2.4";

/// A data item's category.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Category {
    Sample,
    Event,
    Condition,
}

impl Category {
    pub fn attr(self) -> &'static str {
        match self {
            Category::Sample => "SAMPLE",
            Category::Event => "EVENT",
            Category::Condition => "CONDITION",
        }
    }
    /// The element that groups observations of this category in a
    /// ComponentStream (Part 3 §5.3: Samples, Events, Condition).
    pub fn group(self) -> &'static str {
        match self {
            Category::Sample => "Samples",
            Category::Event => "Events",
            Category::Condition => "Condition",
        }
    }
}

/// One component of the device.
#[derive(Debug, Clone, Copy)]
pub struct ComponentDef {
    /// Element name in the Devices document (`Linear`, `Path`, …).
    pub element: &'static str,
    pub id: &'static str,
    pub name: &'static str,
    /// Index of the parent component; `None` for the device itself.
    pub parent: Option<usize>,
}

/// One data item.
#[derive(Debug, Clone, Copy)]
pub struct DataItemDef {
    pub id: &'static str,
    /// Index into [`COMPONENTS`].
    pub component: usize,
    pub category: Category,
    /// The `type` attribute (`POSITION`, `EXECUTION`, …).
    pub kind: &'static str,
    pub sub_type: Option<&'static str>,
    pub units: Option<&'static str>,
    pub name: Option<&'static str>,
    /// The observation's element name in Streams documents (`Position`);
    /// conditions use `Normal`, `Warning`, `Fault` or `Unavailable`.
    pub element: &'static str,
}

pub const DEVICE: usize = 0;
const AXES: usize = 1;
const X: usize = 2;
const Y: usize = 3;
const Z: usize = 4;
const A: usize = 5;
const B: usize = 6;
const SPINDLE: usize = 7;
const CONTROLLER: usize = 8;
const PATH: usize = 9;
const AUX: usize = 10;
const TORCH: usize = 11;
const SCANNER: usize = 12;

pub const COMPONENTS: [ComponentDef; 13] = [
    ComponentDef {
        element: "Device",
        id: "cell",
        name: "",
        parent: None,
    },
    ComponentDef {
        element: "Axes",
        id: "axes",
        name: "base",
        parent: Some(DEVICE),
    },
    ComponentDef {
        element: "Linear",
        id: "x",
        name: "X",
        parent: Some(AXES),
    },
    ComponentDef {
        element: "Linear",
        id: "y",
        name: "Y",
        parent: Some(AXES),
    },
    ComponentDef {
        element: "Linear",
        id: "z",
        name: "Z",
        parent: Some(AXES),
    },
    ComponentDef {
        element: "Rotary",
        id: "a",
        name: "A",
        parent: Some(AXES),
    },
    ComponentDef {
        element: "Rotary",
        id: "b",
        name: "B",
        parent: Some(AXES),
    },
    ComponentDef {
        element: "Rotary",
        id: "spindle",
        name: "S",
        parent: Some(AXES),
    },
    ComponentDef {
        element: "Controller",
        id: "controller",
        name: "controller",
        parent: Some(DEVICE),
    },
    ComponentDef {
        element: "Path",
        id: "path",
        name: "path",
        parent: Some(CONTROLLER),
    },
    ComponentDef {
        element: "Auxiliaries",
        id: "aux",
        name: "auxiliaries",
        parent: Some(DEVICE),
    },
    ComponentDef {
        element: "Deposition",
        id: "torch",
        name: "pta_torch",
        parent: Some(AUX),
    },
    ComponentDef {
        element: "Sensor",
        id: "scanner",
        name: "scanner",
        parent: Some(AUX),
    },
];

const fn item(
    id: &'static str,
    component: usize,
    category: Category,
    kind: &'static str,
    element: &'static str,
) -> DataItemDef {
    DataItemDef {
        id,
        component,
        category,
        kind,
        sub_type: None,
        units: None,
        name: None,
        element,
    }
}

const fn with(
    d: DataItemDef,
    sub_type: Option<&'static str>,
    units: Option<&'static str>,
    name: Option<&'static str>,
) -> DataItemDef {
    DataItemDef {
        sub_type,
        units,
        name,
        ..d
    }
}

use Category::{Condition, Event, Sample};

const MM: Option<&str> = Some("MILLIMETER");
const DEG: Option<&str> = Some("DEGREE");
const ACTUAL: Option<&str> = Some("ACTUAL");
const COMMANDED: Option<&str> = Some("COMMANDED");

/// Indices into [`DATA_ITEMS`], for the code that fills them.
pub mod di {
    pub const AVAIL: usize = 0;
    pub const ASSET_CHANGED: usize = 1;
    pub const ASSET_REMOVED: usize = 2;
    pub const X: usize = 3;
    pub const Y: usize = 4;
    pub const Z: usize = 5;
    pub const A: usize = 6;
    pub const B: usize = 7;
    pub const SPINDLE_SPEED: usize = 8;
    pub const SPINDLE_MODE: usize = 9;
    pub const ESTOP: usize = 10;
    pub const COMMS: usize = 11;
    pub const SYSTEM: usize = 12;
    pub const EXECUTION: usize = 13;
    pub const MODE: usize = 14;
    pub const PROGRAM: usize = 15;
    pub const LINE: usize = 16;
    pub const FEED: usize = 17;
    pub const JOB_ID: usize = 18;
    pub const JOB_STATE: usize = 19;
    pub const TORCH_AVAIL: usize = 20;
    pub const ARC_CURRENT: usize = 21;
    pub const GAS_FLOW: usize = 22;
    pub const ARC: usize = 23;
    pub const PILOT: usize = 24;
    pub const POWDER: usize = 25;
    pub const TORCH_SYSTEM: usize = 26;
    pub const SCANNER_AVAIL: usize = 27;
}

pub const DATA_ITEMS: [DataItemDef; 28] = [
    item("avail", DEVICE, Event, "AVAILABILITY", "Availability"),
    item("asset_chg", DEVICE, Event, "ASSET_CHANGED", "AssetChanged"),
    item("asset_rem", DEVICE, Event, "ASSET_REMOVED", "AssetRemoved"),
    with(
        item("x_pos", X, Sample, "POSITION", "Position"),
        ACTUAL,
        MM,
        None,
    ),
    with(
        item("y_pos", Y, Sample, "POSITION", "Position"),
        ACTUAL,
        MM,
        None,
    ),
    with(
        item("z_pos", Z, Sample, "POSITION", "Position"),
        ACTUAL,
        MM,
        None,
    ),
    with(
        item("a_pos", A, Sample, "ANGLE", "Angle"),
        ACTUAL,
        DEG,
        None,
    ),
    with(
        item("b_pos", B, Sample, "ANGLE", "Angle"),
        ACTUAL,
        DEG,
        None,
    ),
    with(
        item(
            "s_speed",
            SPINDLE,
            Sample,
            "ROTARY_VELOCITY",
            "RotaryVelocity",
        ),
        ACTUAL,
        Some("REVOLUTION/MINUTE"),
        None,
    ),
    item("s_mode", SPINDLE, Event, "ROTARY_MODE", "RotaryMode"),
    item(
        "estop",
        CONTROLLER,
        Event,
        "EMERGENCY_STOP",
        "EmergencyStop",
    ),
    item("ctrl_comms", CONTROLLER, Condition, "COMMUNICATIONS", ""),
    item("ctrl_system", CONTROLLER, Condition, "SYSTEM", ""),
    item("execution", PATH, Event, "EXECUTION", "Execution"),
    item("mode", PATH, Event, "CONTROLLER_MODE", "ControllerMode"),
    item("program", PATH, Event, "PROGRAM", "Program"),
    with(
        item("line", PATH, Event, "LINE_NUMBER", "LineNumber"),
        Some("ABSOLUTE"),
        None,
        None,
    ),
    with(
        item("feed", PATH, Sample, "PATH_FEEDRATE", "PathFeedrate"),
        ACTUAL,
        Some("MILLIMETER/SECOND"),
        None,
    ),
    with(
        item(
            "job_id",
            PATH,
            Event,
            "PROCESS_OCCURRENCE_ID",
            "ProcessOccurrenceId",
        ),
        None,
        None,
        Some("job"),
    ),
    with(
        item("job_state", PATH, Event, "PROCESS_STATE", "ProcessState"),
        None,
        None,
        Some("job_state"),
    ),
    item("torch_avail", TORCH, Event, "AVAILABILITY", "Availability"),
    with(
        item("arc_current", TORCH, Sample, "AMPERAGE_DC", "AmperageDC"),
        COMMANDED,
        Some("AMPERE"),
        Some("arc_current"),
    ),
    with(
        item("gas_flow", TORCH, Sample, "FLOW", "Flow"),
        COMMANDED,
        Some("LITER/SECOND"),
        Some("powder_gas_flow"),
    ),
    with(
        item("arc", TORCH, Event, "POWER_STATE", "PowerState"),
        None,
        None,
        Some("arc"),
    ),
    with(
        item("pilot", TORCH, Event, "POWER_STATE", "PowerState"),
        None,
        None,
        Some("pilot_arc"),
    ),
    with(
        item("powder", TORCH, Event, "VALVE_STATE", "ValveState"),
        None,
        None,
        Some("powder_gas"),
    ),
    item("torch_system", TORCH, Condition, "SYSTEM", ""),
    item(
        "scanner_avail",
        SCANNER,
        Event,
        "AVAILABILITY",
        "Availability",
    ),
];

/// Escapes text for XML content and attribute values.
pub fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            // XML 1.0 forbids most control characters even escaped.
            c if (c as u32) < 0x20 && !matches!(c, '\t' | '\n' | '\r') => out.push(' '),
            c => out.push(c),
        }
    }
    out
}

/// Who the device is, for documents.
#[derive(Debug, Clone)]
pub struct DeviceInfo {
    pub uuid: String,
    pub name: String,
}

fn data_item_xml(out: &mut String, d: &DataItemDef, indent: &str) {
    out.push_str(&format!(
        "{indent}<DataItem category=\"{}\" id=\"{}\" type=\"{}\"",
        d.category.attr(),
        d.id,
        d.kind
    ));
    if let Some(s) = d.sub_type {
        out.push_str(&format!(" subType=\"{s}\""));
    }
    if let Some(u) = d.units {
        out.push_str(&format!(" units=\"{u}\""));
    }
    if let Some(n) = d.name {
        out.push_str(&format!(" name=\"{n}\""));
    }
    out.push_str("/>\n");
}

fn component_xml(out: &mut String, index: usize, depth: usize, device: &DeviceInfo) {
    let c = &COMPONENTS[index];
    let indent = "  ".repeat(depth);
    if index == DEVICE {
        out.push_str(&format!(
            "{indent}<Device id=\"{}\" name=\"{}\" uuid=\"{}\" mtconnectVersion=\"{SCHEMA}\">\n",
            c.id,
            esc(&device.name),
            esc(&device.uuid)
        ));
        out.push_str(&format!(
            "{indent}  <Description manufacturer=\"mendcell\" model=\"hybrid repair cell\">Scan, mill and PTA re-deposit cell (gantry XYZ, rotary table A/B)</Description>\n"
        ));
    } else {
        out.push_str(&format!(
            "{indent}<{} id=\"{}\" name=\"{}\">\n",
            c.element, c.id, c.name
        ));
    }
    let items: Vec<&DataItemDef> = DATA_ITEMS.iter().filter(|d| d.component == index).collect();
    if !items.is_empty() {
        out.push_str(&format!("{indent}  <DataItems>\n"));
        for d in items {
            data_item_xml(out, d, &format!("{indent}    "));
        }
        out.push_str(&format!("{indent}  </DataItems>\n"));
    }
    let children: Vec<usize> = (0..COMPONENTS.len())
        .filter(|&i| COMPONENTS[i].parent == Some(index))
        .collect();
    if !children.is_empty() {
        out.push_str(&format!("{indent}  <Components>\n"));
        for child in children {
            component_xml(out, child, depth + 2, device);
        }
        out.push_str(&format!("{indent}  </Components>\n"));
    }
    out.push_str(&format!("{indent}</{}>\n", c.element));
}

/// The attributes every document header carries (Part 1 §6.5).
#[derive(Debug, Clone)]
pub struct HeaderInfo {
    pub creation_time: String,
    pub instance_id: u64,
    pub device_model_change_time: String,
    pub buffer_size: u64,
}

impl HeaderInfo {
    fn common(&self) -> String {
        format!(
            "creationTime=\"{}\" sender=\"mendcell\" instanceId=\"{}\" version=\"{VERSION}\" deviceModelChangeTime=\"{}\"",
            self.creation_time, self.instance_id, self.device_model_change_time
        )
    }
}

fn root_open(out: &mut String, root: &str, ns: &str) {
    out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    out.push_str(&format!(
        "<{root} xmlns=\"urn:mtconnect.org:{ns}:{SCHEMA}\" xmlns:m=\"urn:mtconnect.org:{ns}:{SCHEMA}\" \
         xmlns:xsi=\"http://www.w3.org/2001/XMLSchema-instance\" \
         xsi:schemaLocation=\"urn:mtconnect.org:{ns}:{SCHEMA} http://schemas.mtconnect.org/schemas/{ns}_{SCHEMA}.xsd\">\n"
    ));
}

/// The MTConnectDevices document (`/probe`).
pub fn probe_xml(header: &HeaderInfo, device: &DeviceInfo, asset_count: usize) -> String {
    let mut out = String::new();
    root_open(&mut out, "MTConnectDevices", "MTConnectDevices");
    out.push_str(&format!(
        "  <Header {} bufferSize=\"{}\" assetBufferSize=\"{}\" assetCount=\"{asset_count}\"/>\n",
        header.common(),
        header.buffer_size,
        ASSET_BUFFER_SIZE
    ));
    out.push_str("  <Devices>\n");
    component_xml(&mut out, DEVICE, 2, device);
    out.push_str("  </Devices>\n</MTConnectDevices>\n");
    out
}

/// Assets this agent keeps (none yet; the count is in every header).
pub const ASSET_BUFFER_SIZE: u64 = 1024;

/// The MTConnectAssets document (`/assets`): this cell publishes no assets
/// yet, so it is the header and an empty list.
pub fn assets_xml(header: &HeaderInfo) -> String {
    let mut out = String::new();
    root_open(&mut out, "MTConnectAssets", "MTConnectAssets");
    out.push_str(&format!(
        "  <Header {} assetBufferSize=\"{ASSET_BUFFER_SIZE}\" assetCount=\"0\"/>\n  <Assets/>\n</MTConnectAssets>\n",
        header.common()
    ));
    out
}

/// Error codes of the MTConnectError document (Part 1 §8.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    Unauthorized,
    OutOfRange,
    InvalidRequest,
    Unsupported,
    NoDevice,
    InternalError,
}

impl ErrorCode {
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::Unauthorized => "UNAUTHORIZED",
            ErrorCode::OutOfRange => "OUT_OF_RANGE",
            ErrorCode::InvalidRequest => "INVALID_REQUEST",
            ErrorCode::Unsupported => "UNSUPPORTED",
            ErrorCode::NoDevice => "NO_DEVICE",
            ErrorCode::InternalError => "INTERNAL_ERROR",
        }
    }
}

/// The MTConnectError document.
pub fn error_xml(header: &HeaderInfo, code: ErrorCode, message: &str) -> String {
    let mut out = String::new();
    root_open(&mut out, "MTConnectError", "MTConnectError");
    out.push_str(&format!(
        "  <Header creationTime=\"{}\" sender=\"mendcell\" instanceId=\"{}\" version=\"{VERSION}\" bufferSize=\"{}\"/>\n",
        header.creation_time, header.instance_id, header.buffer_size
    ));
    out.push_str(&format!(
        "  <Errors>\n    <Error errorCode=\"{}\">{}</Error>\n  </Errors>\n</MTConnectError>\n",
        code.as_str(),
        esc(message)
    ));
    out
}

fn data_item_json(d: &DataItemDef) -> serde_json::Value {
    let mut v = serde_json::json!({"category": d.category.attr(), "id": d.id, "type": d.kind});
    if let Some(s) = d.sub_type {
        v["subType"] = s.into();
    }
    if let Some(u) = d.units {
        v["units"] = u.into();
    }
    if let Some(n) = d.name {
        v["name"] = n.into();
    }
    v
}

fn component_json(index: usize, device: &DeviceInfo) -> serde_json::Value {
    let c = &COMPONENTS[index];
    let mut v = if index == DEVICE {
        serde_json::json!({"id": c.id, "name": device.name, "uuid": device.uuid})
    } else {
        serde_json::json!({"id": c.id, "name": c.name})
    };
    let items: Vec<serde_json::Value> = DATA_ITEMS
        .iter()
        .filter(|d| d.component == index)
        .map(|d| serde_json::json!({"DataItem": data_item_json(d)}))
        .collect();
    if !items.is_empty() {
        v["DataItems"] = items.into();
    }
    let children: Vec<serde_json::Value> = (0..COMPONENTS.len())
        .filter(|&i| COMPONENTS[i].parent == Some(index))
        .map(|i| serde_json::json!({ COMPONENTS[i].element: component_json(i, device) }))
        .collect();
    if !children.is_empty() {
        v["Components"] = children.into();
    }
    v
}

/// The probe as JSON (the MTConnect agent's JSON version 1 layout: element
/// names become keys, lists are arrays of one-key objects).
pub fn probe_json(header: &HeaderInfo, device: &DeviceInfo) -> serde_json::Value {
    serde_json::json!({"MTConnectDevices": {
        "Header": {
            "creationTime": header.creation_time, "sender": "mendcell",
            "instanceId": header.instance_id, "version": VERSION,
            "deviceModelChangeTime": header.device_model_change_time,
            "bufferSize": header.buffer_size, "assetBufferSize": ASSET_BUFFER_SIZE, "assetCount": 0,
        },
        "Devices": [{"Device": component_json(DEVICE, device)}],
    }})
}

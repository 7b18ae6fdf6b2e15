//! MTConnectStreams documents (Part 1 §6.3, Part 3 "Observation Information
//! Model") in XML and JSON: observations grouped by component, each
//! component's Samples, Events and Condition in that order.

use super::agent::{Observation, Sequences, Value};
use super::model::{
    esc, Category, DeviceInfo, HeaderInfo, COMPONENTS, DATA_ITEMS, SCHEMA, VERSION,
};

/// Milliseconds since the epoch as an MTConnect timestamp (UTC, ms).
pub fn timestamp(ms: u64) -> String {
    let t = std::time::UNIX_EPOCH + std::time::Duration::from_millis(ms);
    humantime::format_rfc3339_millis(t).to_string()
}

/// Observations of one component, by category, in sequence order.
fn grouped(obs: &[Observation]) -> Vec<(usize, [Vec<&Observation>; 3])> {
    let mut out: Vec<(usize, [Vec<&Observation>; 3])> = Vec::new();
    for c in 0..COMPONENTS.len() {
        let mut groups: [Vec<&Observation>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        for o in obs.iter().filter(|o| DATA_ITEMS[o.item].component == c) {
            let slot = match DATA_ITEMS[o.item].category {
                Category::Sample => 0,
                Category::Event => 1,
                Category::Condition => 2,
            };
            groups[slot].push(o);
        }
        if groups.iter().any(|g| !g.is_empty()) {
            for g in &mut groups {
                g.sort_by_key(|o| o.sequence);
            }
            out.push((c, groups));
        }
    }
    out
}

fn observation_xml(out: &mut String, o: &Observation) {
    let d = &DATA_ITEMS[o.item];
    let ts = timestamp(o.time_ms);
    let common = format!(
        "dataItemId=\"{}\" timestamp=\"{ts}\" sequence=\"{}\"",
        d.id, o.sequence
    );
    let mut attrs = common;
    if let Some(n) = d.name {
        attrs.push_str(&format!(" name=\"{n}\""));
    }
    if let Some(s) = d.sub_type {
        attrs.push_str(&format!(" subType=\"{s}\""));
    }
    if d.category == Category::Condition {
        attrs.push_str(&format!(" type=\"{}\"", d.kind));
        match &o.value {
            Value::Condition(level, message) => {
                // A fault or warning names the condition it raises (2.x
                // `conditionId`); one per data item here.
                if *level == super::agent::Level::Normal || message.is_empty() {
                    out.push_str(&format!("          <{} {attrs}/>\n", level.element()));
                } else {
                    out.push_str(&format!(
                        "          <{el} {attrs} conditionId=\"{}\">{}</{el}>\n",
                        d.id,
                        esc(message),
                        el = level.element()
                    ));
                }
            }
            _ => out.push_str(&format!("          <Unavailable {attrs}/>\n")),
        }
        return;
    }
    if d.element == "AssetChanged" || d.element == "AssetRemoved" {
        attrs.push_str(" assetType=\"UNAVAILABLE\"");
    }
    let value = match &o.value {
        Value::Text(t) => esc(t),
        _ => "UNAVAILABLE".to_owned(),
    };
    out.push_str(&format!(
        "          <{el} {attrs}>{value}</{el}>\n",
        el = d.element
    ));
}

/// The streams header attributes.
fn header_attrs(header: &HeaderInfo, seq: &Sequences) -> String {
    format!(
        "creationTime=\"{}\" sender=\"mendcell\" instanceId=\"{}\" version=\"{VERSION}\" \
         deviceModelChangeTime=\"{}\" bufferSize=\"{}\" nextSequence=\"{}\" firstSequence=\"{}\" lastSequence=\"{}\"",
        header.creation_time,
        header.instance_id,
        header.device_model_change_time,
        header.buffer_size,
        seq.next,
        seq.first,
        seq.last
    )
}

/// An MTConnectStreams document with `obs`.
pub fn streams_xml(
    header: &HeaderInfo,
    seq: &Sequences,
    device: &DeviceInfo,
    obs: &[Observation],
) -> String {
    let mut out = String::new();
    out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    out.push_str(&format!(
        "<MTConnectStreams xmlns=\"urn:mtconnect.org:MTConnectStreams:{SCHEMA}\" \
         xmlns:m=\"urn:mtconnect.org:MTConnectStreams:{SCHEMA}\" \
         xmlns:xsi=\"http://www.w3.org/2001/XMLSchema-instance\" \
         xsi:schemaLocation=\"urn:mtconnect.org:MTConnectStreams:{SCHEMA} http://schemas.mtconnect.org/schemas/MTConnectStreams_{SCHEMA}.xsd\">\n"
    ));
    out.push_str(&format!("  <Header {}/>\n", header_attrs(header, seq)));
    let groups = grouped(obs);
    if groups.is_empty() {
        // A heartbeat or an empty sample: the header alone says where to go on.
        out.push_str("  <Streams/>\n</MTConnectStreams>\n");
        return out;
    }
    out.push_str("  <Streams>\n");
    out.push_str(&format!(
        "    <DeviceStream name=\"{}\" uuid=\"{}\">\n",
        esc(&device.name),
        esc(&device.uuid)
    ));
    for (c, groups) in groups {
        let comp = &COMPONENTS[c];
        let name = if c == super::model::DEVICE {
            device.name.clone()
        } else {
            comp.name.to_owned()
        };
        out.push_str(&format!(
            "      <ComponentStream component=\"{}\" componentId=\"{}\" name=\"{}\">\n",
            comp.element,
            comp.id,
            esc(&name)
        ));
        for (i, group) in groups.iter().enumerate() {
            if group.is_empty() {
                continue;
            }
            let tag = [Category::Sample, Category::Event, Category::Condition][i].group();
            out.push_str(&format!("        <{tag}>\n"));
            for o in group {
                observation_xml(&mut out, o);
            }
            out.push_str(&format!("        </{tag}>\n"));
        }
        out.push_str("      </ComponentStream>\n");
    }
    out.push_str("    </DeviceStream>\n  </Streams>\n</MTConnectStreams>\n");
    out
}

/// The same document as JSON (element names as keys, the value under
/// `value`, conditions under their level's name).
pub fn streams_json(
    header: &HeaderInfo,
    seq: &Sequences,
    device: &DeviceInfo,
    obs: &[Observation],
) -> serde_json::Value {
    let mut components = Vec::new();
    for (c, groups) in grouped(obs) {
        let comp = &COMPONENTS[c];
        let mut cs = serde_json::json!({
            "component": comp.element, "componentId": comp.id,
            "name": if c == super::model::DEVICE { device.name.as_str() } else { comp.name },
        });
        for (i, group) in groups.iter().enumerate() {
            if group.is_empty() {
                continue;
            }
            let tag = [Category::Sample, Category::Event, Category::Condition][i].group();
            let items: Vec<serde_json::Value> = group
                .iter()
                .map(|o| {
                    let d = &DATA_ITEMS[o.item];
                    let mut v = serde_json::json!({
                        "dataItemId": d.id, "timestamp": timestamp(o.time_ms), "sequence": o.sequence,
                    });
                    if let Some(n) = d.name {
                        v["name"] = n.into();
                    }
                    if let Some(s) = d.sub_type {
                        v["subType"] = s.into();
                    }
                    let element = match &o.value {
                        Value::Condition(level, message) => {
                            v["type"] = d.kind.into();
                            if !message.is_empty() {
                                v["value"] = message.as_str().into();
                            }
                            level.element()
                        }
                        Value::Unavailable if d.category == Category::Condition => {
                            v["type"] = d.kind.into();
                            "Unavailable"
                        }
                        Value::Text(t) => {
                            v["value"] = t.as_str().into();
                            d.element
                        }
                        Value::Unavailable => {
                            v["value"] = "UNAVAILABLE".into();
                            d.element
                        }
                    };
                    serde_json::json!({ element: v })
                })
                .collect();
            cs[tag] = items.into();
        }
        components.push(serde_json::json!({"ComponentStream": cs}));
    }
    serde_json::json!({"MTConnectStreams": {
        "Header": {
            "creationTime": header.creation_time, "sender": "mendcell",
            "instanceId": header.instance_id, "version": VERSION,
            "deviceModelChangeTime": header.device_model_change_time,
            "bufferSize": header.buffer_size, "nextSequence": seq.next,
            "firstSequence": seq.first, "lastSequence": seq.last,
        },
        "Streams": [{"DeviceStream": {"name": device.name, "uuid": device.uuid, "ComponentStreams": components}}],
    }})
}

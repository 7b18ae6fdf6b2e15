//! MTConnect documents in tests: validation against the MTConnect 2.4 XSDs
//! (../shared/mtconnect, with xmllint) and reading observations.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;

const MT: &str = "urn:mtconnect.org:MTConnectStreams:2.4";

pub fn schema_dir() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        let candidates = [
            std::env::var_os("MENDCELL_SHARED_MTCONNECT").map(PathBuf::from),
            std::env::var_os("MENDCELL_SHARED_DATA").map(|d| PathBuf::from(d).join("../mtconnect")),
            mendcell_test_support::beside_an_ancestor("shared/mtconnect"),
        ];
        let found = candidates
            .into_iter()
            .flatten()
            .find(|d| d.join("MTConnectStreams_2.4_1.0.xsd").is_file());
        let Some(src) = found else {
            assert!(
                std::env::var_os("CI").is_none(),
                "MTConnect XSDs not found (../shared/mtconnect); set MENDCELL_SHARED_MTCONNECT"
            );
            eprintln!("SKIPPED: XSD validation, MTConnect schemas not found (set MENDCELL_SHARED_MTCONNECT)");
            return None;
        };
        if std::process::Command::new("xmllint")
            .arg("--version")
            .output()
            .is_err()
        {
            assert!(
                std::env::var_os("CI").is_none(),
                "xmllint not on PATH; CI must install it: apt-get install -y libxml2-utils"
            );
            eprintln!("SKIPPED: XSD validation, xmllint not installed (apt-get install libxml2-utils)");
            return None;
        }
        // The schemas import xlink.xsd from beside them; ship the two XLink
        // declarations they use (tests/mtconnect/xlink.xsd) next to copies.
        // One fixed directory (rewritten by every run) so runs leave no litter.
        let dir = std::env::temp_dir().join("mendcell-mtconnect-xsd");
        std::fs::create_dir_all(&dir).unwrap();
        for name in [
            "MTConnectDevices_2.4_1.0.xsd",
            "MTConnectStreams_2.4_1.0.xsd",
            "MTConnectAssets_2.4_1.0.xsd",
            "MTConnectError_2.4_1.0.xsd",
        ] {
            std::fs::copy(src.join(name), dir.join(name)).unwrap();
        }
        std::fs::copy(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/mtconnect/xlink.xsd"),
            dir.join("xlink.xsd"),
        )
        .unwrap();
        Some(dir)
    })
    .as_deref()
}

/// Validates `doc` against the MTConnect 2.4 schema of its root element.
pub fn validate(doc: &str) {
    let root = roxmltree::Document::parse(doc)
        .unwrap_or_else(|e| panic!("not well-formed XML: {e}\n{doc}"))
        .root_element()
        .tag_name()
        .name()
        .to_owned();
    let Some(dir) = schema_dir() else {
        return;
    };
    let xsd = match root.as_str() {
        "MTConnectDevices" => "MTConnectDevices_2.4_1.0.xsd",
        "MTConnectStreams" => "MTConnectStreams_2.4_1.0.xsd",
        "MTConnectAssets" => "MTConnectAssets_2.4_1.0.xsd",
        "MTConnectError" => "MTConnectError_2.4_1.0.xsd",
        other => panic!("unexpected root element {other}"),
    };
    let file = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(file.path(), doc).unwrap();
    let out = std::process::Command::new("xmllint")
        .arg("--noout")
        .arg("--schema")
        .arg(dir.join(xsd))
        .arg(file.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{root} does not validate against {xsd}:\n{}\n{doc}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// (element name, dataItemId, sequence, text) of every observation.
pub fn observations(doc: &str) -> Vec<(String, String, u64, String)> {
    let d = roxmltree::Document::parse(doc).unwrap();
    d.descendants()
        .filter(|n| n.is_element() && n.attribute("dataItemId").is_some())
        .map(|n| {
            (
                n.tag_name().name().to_owned(),
                n.attribute("dataItemId").unwrap().to_owned(),
                n.attribute("sequence").unwrap().parse().unwrap(),
                n.text().unwrap_or_default().to_owned(),
            )
        })
        .collect()
}

pub fn header_attr(doc: &str, name: &str) -> u64 {
    let d = roxmltree::Document::parse(doc).unwrap();
    let h = d
        .descendants()
        .find(|n| n.has_tag_name((MT, "Header")))
        .expect("a Header");
    h.attribute(name).unwrap().parse().unwrap()
}

pub fn values_of(doc: &str, item: &str) -> Vec<String> {
    let mut obs = observations(doc);
    obs.sort_by_key(|o| o.2);
    obs.into_iter()
        .filter(|o| o.1 == item)
        .map(|o| o.3)
        .collect()
}

/// Reads a multipart/x-mixed-replace stream until `until` holds for the
/// documents so far; returns them.
pub async fn read_stream(
    r: reqwest::Response,
    mut until: impl FnMut(&[String]) -> bool,
) -> Vec<String> {
    let ct = r.headers()["content-type"].to_str().unwrap().to_owned();
    assert!(ct.starts_with("multipart/x-mixed-replace"), "{ct}");
    let boundary = ct.split("boundary=").nth(1).unwrap().to_owned();
    let mut r = r;
    let mut buf = String::new();
    let mut docs = Vec::new();
    loop {
        let chunk = tokio::time::timeout(Duration::from_secs(60), r.chunk())
            .await
            .expect("a part within the safety timeout")
            .unwrap()
            .expect("the stream stays open");
        buf.push_str(std::str::from_utf8(&chunk).unwrap());
        // Parts: --boundary CRLF headers CRLF CRLF body CRLF.
        while let Some(start) = buf.find(&format!("--{boundary}\r\n")) {
            let Some(head_end) = buf[start..].find("\r\n\r\n").map(|i| start + i + 4) else {
                break;
            };
            let head = &buf[start..head_end];
            let len: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("Content-length: "))
                .expect("a Content-length")
                .trim()
                .parse()
                .unwrap();
            if buf.len() < head_end + len {
                break;
            }
            docs.push(buf[head_end..head_end + len].to_owned());
            buf.drain(..head_end + len);
        }
        if until(&docs) {
            return docs;
        }
    }
}

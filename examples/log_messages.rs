//! Prints every record of an MCAP file that carries data, one per line, in file order:
//! `message <topic> <log_time> <payload>`, `metadata <name> <json of its map>` and
//! `attachment <name> <byte count> <FNV-1a of the bytes>`.
//!
//! A development tool: `tools/log-digest.sh` pipes it through `sort | sha256sum` to compare the
//! logs of two builds message for message, whatever order the messages were written in.
//!
//! ```text
//! cargo run --release --example log_messages -- FILE.mcap
//! ```

use std::io::Write;

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: log_messages FILE.mcap")?;
    let bytes = std::fs::read(&path)?;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for message in mcap::MessageStream::new(&bytes)? {
        let m = message?;
        writeln!(
            out,
            "message {} {} {}",
            m.channel.topic,
            m.log_time,
            String::from_utf8_lossy(&m.data)
        )?;
    }
    let summary = mcap::Summary::read(&bytes)?.ok_or("the file has no summary section")?;
    for index in &summary.metadata_indexes {
        let meta = mcap::read::metadata(&bytes, index)?;
        writeln!(out, "metadata {} {:?}", meta.name, meta.metadata)?;
    }
    for index in &summary.attachment_indexes {
        let a = mcap::read::attachment(&bytes, index)?;
        writeln!(
            out,
            "attachment {} {} {:016x}",
            a.name,
            a.data.len(),
            fnv1a(&a.data)
        )?;
    }
    Ok(())
}

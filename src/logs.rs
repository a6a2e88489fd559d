//! How the log lines reach whoever reads them. Under systemd (`JOURNAL_STREAM` set), each line
//! starts with its syslog priority, `<3>` to `<7>`, which journald takes as the entry's priority
//! and strips (`SyslogLevelPrefix=`, on by default): `journalctl -p warning` then shows the
//! warnings. Elsewhere the lines are left as they are.

use std::fmt;

use tracing::{Event, Level, Subscriber};
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;

/// The syslog priority of a `tracing` level: error 3, warning 4, info 6, debug and trace 7.
pub fn syslog_priority(level: Level) -> u8 {
    match level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        _ => 7,
    }
}

/// Whether stderr goes to the journal: systemd says so in `JOURNAL_STREAM` (device and inode of
/// the stream it connected).
pub fn to_journal() -> bool {
    std::env::var_os("JOURNAL_STREAM").is_some_and(|v| !v.is_empty())
}

/// An event format that puts the syslog priority in front of what `inner` writes.
#[derive(Debug, Clone)]
pub struct Prioritised<F>(pub F);

impl<S, N, F> FormatEvent<S, N> for Prioritised<F>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(&self, ctx: &FmtContext<'_, S, N>, mut writer: Writer<'_>, event: &Event<'_>) -> fmt::Result {
        write!(writer, "<{}>", syslog_priority(*event.metadata().level()))?;
        self.0.format_event(ctx, writer, event)
    }
}

/// A number for people: rounded to `digits` decimals, so that `1.0` shows for
/// `0.9999999999999982` (the mission log keeps the exact value).
pub fn round(x: f64, digits: i32) -> f64 {
    let scale = 10f64.powi(digits);
    (x * scale).round() / scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_map_to_syslog_priorities() {
        let p: Vec<u8> = [Level::ERROR, Level::WARN, Level::INFO, Level::DEBUG, Level::TRACE]
            .into_iter()
            .map(syslog_priority)
            .collect();
        assert_eq!(p, [3, 4, 6, 7, 7]);
    }

    #[test]
    fn numbers_for_people_are_rounded() {
        assert_eq!(round(0.999_999_999_999_998_2, 3), 1.0);
        assert_eq!(round(2_446.553_203_092_022_6, 1), 2_446.6);
        assert_eq!(round(-0.0004, 3), -0.0);
    }
}

//! The UTC time base of a lockstep session: the instant simulated time 0 stands for.
//!
//! A scenario's `start_utc = 2026-01-01T00:00:00Z` (a TOML offset date-time) puts the session
//! on the real calendar, so its recording and its candump export carry epoch timestamps as a
//! live capture does (can-utils' `log2asc` and python-can's ASC reader expect them). The default
//! is fixed ([`DEFAULT_START_UTC`]), so reruns stay byte-identical.
//!
//! The conversion is written out (Howard Hinnant's `days_from_civil`) rather than pulling in a
//! calendar crate: `toml_datetime` parses the value but has no epoch conversion, and this is
//! the only calendar arithmetic the bench needs.

use toml::value::{Date, Datetime, Offset, Time};

/// 2026-01-01T00:00:00Z, the default time base, as ns since the UNIX epoch.
pub const DEFAULT_START_UTC_NS: u64 = 1_767_225_600_000_000_000;
/// The default time base as written in a scenario.
pub const DEFAULT_START_UTC: &str = "2026-01-01T00:00:00Z";

/// Days since 1970-01-01 of a proleptic Gregorian date.
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The date of a day count since 1970-01-01.
fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// Why a `start_utc` value cannot be a time base.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum TimeBaseError {
    #[error("needs a full date-time with an offset, e.g. {DEFAULT_START_UTC} (got {0})")]
    Incomplete(String),
    #[error("must lie between 1970-01-01 and 2200-01-01 (got {0})")]
    OutOfRange(String),
}

/// ns since the UNIX epoch of an offset date-time.
pub fn epoch_ns(dt: &Datetime) -> Result<u64, TimeBaseError> {
    let (Some(Date { year, month, day }), Some(t), Some(offset)) = (dt.date, dt.time, dt.offset)
    else {
        return Err(TimeBaseError::Incomplete(dt.to_string()));
    };
    let Time {
        hour,
        minute,
        second,
        nanosecond,
    } = t;
    let days = days_from_civil(i64::from(year), i64::from(month), i64::from(day));
    let offset_min = match offset {
        Offset::Z => 0,
        Offset::Custom { minutes } => i64::from(minutes),
    };
    let secs = days * 86_400
        + i64::from(hour) * 3600
        + i64::from(minute) * 60
        + i64::from(second.unwrap_or(0))
        - offset_min * 60;
    // 2200-01-01 keeps every session of up to 30 days far inside u64 nanoseconds.
    if !(0..7_258_118_400).contains(&secs) {
        return Err(TimeBaseError::OutOfRange(dt.to_string()));
    }
    Ok(secs as u64 * 1_000_000_000 + u64::from(nanosecond.unwrap_or(0)))
}

/// RFC 3339 UTC form of ns since the epoch, e.g. `2026-01-01T00:00:00.100000000Z`.
pub fn format_utc(ns: u64) -> String {
    let secs = (ns / 1_000_000_000) as i64;
    let frac = ns % 1_000_000_000;
    let (y, m, d) = civil_from_days(secs.div_euclid(86_400));
    let s = secs.rem_euclid(86_400);
    let (hh, mm, ss) = (s / 3600, s % 3600 / 60, s % 60);
    if frac == 0 {
        format!("{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}Z")
    } else {
        format!("{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}.{frac:09}Z")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dt(s: &str) -> Datetime {
        s.parse().unwrap()
    }

    #[test]
    fn the_default_time_base_is_2026_01_01_utc() {
        assert_eq!(epoch_ns(&dt(DEFAULT_START_UTC)), Ok(DEFAULT_START_UTC_NS));
        assert_eq!(format_utc(DEFAULT_START_UTC_NS), DEFAULT_START_UTC);
    }

    #[test]
    fn offsets_fractions_and_leap_days_convert_like_date_minus_u() {
        // `date -u -d 2024-02-29T12:34:56Z +%s` = 1709210096
        assert_eq!(
            epoch_ns(&dt("2024-02-29T14:34:56.25+02:00")),
            Ok(1_709_210_096_250_000_000)
        );
        assert_eq!(epoch_ns(&dt("1970-01-01T00:00:00Z")), Ok(0));
        assert_eq!(
            format_utc(1_709_210_096_250_000_000),
            "2024-02-29T12:34:56.250000000Z"
        );
        for days in [0i64, 59, 365, 10_957, 20_000, 47_482] {
            let (y, m, d) = civil_from_days(days);
            assert_eq!(days_from_civil(y, m, d), days);
        }
    }

    #[test]
    fn local_or_out_of_range_times_are_refused() {
        assert!(matches!(
            epoch_ns(&dt("2026-01-01T00:00:00")),
            Err(TimeBaseError::Incomplete(_))
        ));
        assert!(matches!(
            epoch_ns(&dt("2026-01-01")),
            Err(TimeBaseError::Incomplete(_))
        ));
        assert!(matches!(
            epoch_ns(&dt("1969-12-31T23:59:59Z")),
            Err(TimeBaseError::OutOfRange(_))
        ));
        assert!(matches!(
            epoch_ns(&dt("2300-01-01T00:00:00Z")),
            Err(TimeBaseError::OutOfRange(_))
        ));
    }
}

//! MCAP recording (being written).

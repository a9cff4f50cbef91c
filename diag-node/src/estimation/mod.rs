//! Numerical building blocks of the diagnosis (being written).

//! Steered Euler integration (being written).

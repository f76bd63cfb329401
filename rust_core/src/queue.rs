//! Action-chunk queue (placeholder: being written).

//! PiPER CAN codec and arm-state aggregator (placeholder: being written).

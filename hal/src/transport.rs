//! Byte transports placeholder.

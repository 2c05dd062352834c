//! Models built from engine layers.

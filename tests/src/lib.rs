//! Helpers for dualdrive's cross-process system tests.

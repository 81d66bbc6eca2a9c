//! zima-runtime (in progress).

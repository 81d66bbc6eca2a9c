//! zima-train (in progress).

//! zima-embodiments (in progress).

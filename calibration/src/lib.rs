//! R-Tac tactile sensor model (work in progress).

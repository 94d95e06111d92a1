//! Kinematics of the PP-Tac hand (work in progress).

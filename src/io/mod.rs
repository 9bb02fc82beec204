//! Files in and out: map files, CARMEN logs, trajectories, evaluation.

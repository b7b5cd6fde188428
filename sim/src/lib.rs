//! The simulated kitchen (built in its own issue).

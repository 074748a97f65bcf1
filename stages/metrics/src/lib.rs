//! newton-metrics

//! newton-tracker

//! newton-ingest

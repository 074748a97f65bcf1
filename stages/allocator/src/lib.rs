//! newton-allocator

//! End-to-end tests of the grasp service live in `tests/tests/`; this library is empty.

//! Engine tests with small test stages.

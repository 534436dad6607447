//! ogd-data: everything the stages read.
//!
//! Waymo E2E TFRecords and their frames, model inputs (images, tokens, past states), the synthetic
//! driving world, waypoint verbalization, the reasoning set and the teacher cache.

//! The synthetic 4D echo source: phantoms (pure functions of time, seed and parameters),
//! acoustic geometry and scan conversion, speckle, and the streamer.

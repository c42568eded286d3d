//! Convolution-based volumetric illumination (ICS, SCS, PI-ICS, PI-SCS) on wgpu, with a CPU
//! reference path, image metrics and PNG/EXR output.

//! The review's part of [`ServerHandle`]: freeze, cine cursor, slice planes, picking, refine,
//! exports. Every method checks the stream and its input before changing anything.

use std::sync::Arc;

use bytes::Bytes;
use renderer::mpr::{self, Planes};
use serde::Deserialize;

use super::{
    CineFrame, CursorUpdate, MprSettings, MprUpdate, PublishedPlanes, RefineJob, ReviewError,
    ReviewStatus, RingBounds, RingUpdate, export, planes, refine_settings,
};
use crate::config::ImageFormat;
use crate::handle::ServerHandle;
use crate::state::Shared;

/// Where a click landed: the 3D view or one of the planes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PickOn {
    View,
    Plane,
}

/// `POST /api/mpr/pick`: move the point to what is under image position `(x, y)` (pixel
/// units, `(0, 0)` the image's top-left corner) of the 3D view or of plane `plane`, in the
/// frame `index` (default: the one shown).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PickRequest {
    pub on: PickOn,
    pub plane: Option<usize>,
    pub x: f64,
    pub y: f64,
    pub index: Option<usize>,
}

/// A dashboard's wish for a stream's planes; dropping it withdraws the wish.
#[derive(Debug)]
pub struct PlaneSubscription {
    shared: Arc<Shared>,
    stream: String,
}

impl PlaneSubscription {
    pub fn stream(&self) -> &str {
        &self.stream
    }
}

impl Drop for PlaneSubscription {
    fn drop(&mut self) {
        self.shared.review.add_ws_interest(&self.stream, -1);
    }
}

/// The images a review frame is served as.
#[derive(Debug, Clone)]
pub struct ReviewImage {
    pub bytes: Bytes,
    pub format: ImageFormat,
    /// Whether it is the refined image.
    pub refined: bool,
}

impl ServerHandle {
    fn known(&self, stream: &str) -> Result<(), ReviewError> {
        if self.shared.registry.contains(stream) {
            Ok(())
        } else {
            Err(ReviewError::UnknownStream(stream.to_owned()))
        }
    }

    /// The stream's review (with `frames`, every frame of the ring).
    pub fn review(&self, stream: &str, frames: bool) -> Result<ReviewStatus, ReviewError> {
        self.known(stream)?;
        Ok(self.shared.review.status(stream, frames))
    }

    /// Freezes the stream's view on its newest frame.
    pub fn freeze(&self, stream: &str) -> Result<ReviewStatus, ReviewError> {
        self.known(stream)?;
        self.shared.review.freeze(stream)?;
        Ok(self.shared.review.status(stream, false))
    }

    /// Back to the live view.
    pub fn go_live(&self, stream: &str) -> Result<ReviewStatus, ReviewError> {
        self.known(stream)?;
        self.shared.review.live(stream);
        Ok(self.shared.review.status(stream, false))
    }

    /// Seeks, plays or pauses a frozen stream.
    pub fn review_cursor(
        &self,
        stream: &str,
        u: &CursorUpdate,
    ) -> Result<ReviewStatus, ReviewError> {
        self.known(stream)?;
        self.shared.review.cursor(stream, u)?;
        Ok(self.shared.review.status(stream, false))
    }

    pub fn ring_bounds(&self) -> RingBounds {
        self.shared.review.bounds()
    }

    /// Changes the ring's bounds (checked against their limits first).
    pub fn set_ring_bounds(&self, u: &RingUpdate) -> Result<RingBounds, ReviewError> {
        self.shared.review.set_bounds(u)
    }

    /// The stream's slice-plane settings.
    pub fn mpr(&self, stream: &str) -> Result<MprSettings, ReviewError> {
        self.known(stream)?;
        Ok(self.shared.review.status(stream, false).mpr)
    }

    /// Changes the planes' point, axes or window/level; a point is checked against the frame
    /// shown.
    pub fn set_mpr(&self, stream: &str, u: &MprUpdate) -> Result<MprSettings, ReviewError> {
        self.known(stream)?;
        self.shared.review.set_mpr(stream, u)
    }

    /// Moves the point to what is under a click in the 3D view (the visible surface) or in a
    /// plane (the point moves within that plane).
    pub fn pick(&self, stream: &str, req: &PickRequest) -> Result<MprSettings, ReviewError> {
        self.known(stream)?;
        let super::Taken {
            index,
            frame: f,
            refined,
            mpr: settings,
        } = self.shared.review.take(stream, req.index, false)?;
        let held = f.held.as_ref().ok_or_else(|| {
            ReviewError::Gone(format!(
                "frame {index} no longer holds its volume (dropped for memory): pick on a newer frame"
            ))
        })?;
        let volume = &held.volume;
        let p = match req.on {
            PickOn::View => {
                let scene = refined.as_ref().map_or(&f.scene, |r| &r.scene);
                let (w, h) = (scene.viewport.width, scene.viewport.height);
                let within = |v: f64, n: u32| v.is_finite() && (0.0..=f64::from(n)).contains(&v);
                if !(within(req.x, w) && within(req.y, h)) {
                    return Err(ReviewError::Invalid(format!(
                        "x, y: ({}, {}) is outside the 3D image ({w}×{h} pixels)",
                        req.x, req.y
                    )));
                }
                mpr::pick(volume, scene, req.x, req.y)
                    .ok_or(ReviewError::NothingThere { x: req.x, y: req.y })?
            }
            PickOn::Plane => {
                let plane = req.plane.ok_or_else(|| {
                    ReviewError::Invalid("plane: a click on a plane names it (0, 1 or 2)".into())
                })?;
                let point = settings.point_for(volume.dims);
                Planes::new(volume, point, settings.axes)?.point_at(
                    volume.dims,
                    plane,
                    req.x,
                    req.y,
                )?
            }
        };
        self.shared.review.set_point(stream, p, volume.dims)
    }

    /// The planes of frame `index` (default: the one shown) at the current settings, computed
    /// from its volume while held, else as they were published with it. Asking keeps the live
    /// planes coming for `review.plane_interest_s`.
    pub fn review_planes(
        &self,
        stream: &str,
        index: Option<usize>,
    ) -> Result<Arc<PublishedPlanes>, ReviewError> {
        self.known(stream)?;
        let super::Taken {
            index: i,
            frame: f,
            refined,
            mpr: settings,
        } = self.shared.review.take(stream, index, true)?;
        match &f.held {
            Some(h) => {
                let scene = refined.as_ref().map_or(&f.scene, |r| &r.scene);
                Ok(Arc::new(planes::compute(stream, f.frame(), &h.volume, scene, &settings)?))
            }
            None => f.planes.clone().ok_or_else(|| {
                ReviewError::Gone(format!(
                    "frame {i} holds neither its volume nor planes: nobody asked for planes while it was live, and its volume was dropped for memory"
                ))
            }),
        }
    }

    /// The 3D image of frame `index` (default: the one shown): the refined one when there is.
    pub fn review_image(
        &self,
        stream: &str,
        index: Option<usize>,
    ) -> Result<ReviewImage, ReviewError> {
        self.known(stream)?;
        let super::Taken {
            frame: f, refined, ..
        } = self.shared.review.take(stream, index, false)?;
        Ok(match refined {
            Some(r) => ReviewImage {
                bytes: r.png.clone(),
                format: ImageFormat::Png,
                refined: true,
            },
            None => ReviewImage {
                bytes: f.published.image.clone(),
                format: f.published.meta.format,
                refined: false,
            },
        })
    }

    /// Queues a refine of the frozen frame shown: its volume rendered again with the stream's
    /// current scene at the most accurate point of its frontier. The render thread takes it
    /// between live frames.
    pub fn refine(&self, stream: &str) -> Result<ReviewStatus, ReviewError> {
        self.known(stream)?;
        let review = &self.shared.review;
        if review.status(stream, false).mode != "frozen" {
            return Err(ReviewError::NotFrozen(stream.to_owned()));
        }
        let super::Taken {
            index, frame: f, ..
        } = review.take(stream, None, false)?;
        let held = f.held.as_ref().ok_or_else(|| {
            ReviewError::Gone(format!(
                "frame {index} no longer holds its volume (dropped for memory): refine a newer frame"
            ))
        })?;
        let request = self.shared.scenes.get(stream);
        let points = self.shared.frontiers.points_for(&request.preset);
        let settings = refine_settings(&points, request.method).ok_or_else(|| {
            ReviewError::Invalid(format!(
                "the frontier of preset {:?} has no point",
                request.preset
            ))
        })?;
        let scene = request
            .resolve(&settings)
            .map_err(|e| ReviewError::Invalid(e.to_string()))?;
        review.queue_refine(
            stream,
            RefineJob {
                stream: stream.to_owned(),
                frame: f.frame(),
                volume: held.volume.clone(),
                scene,
                settings,
            },
        );
        Ok(review.status(stream, false))
    }

    /// Frame `index` (default: the one shown) as sRGB PNG or linear EXR.
    pub fn export_frame(
        &self,
        stream: &str,
        index: Option<usize>,
        format: FrameExport,
    ) -> Result<Vec<u8>, ReviewError> {
        self.known(stream)?;
        let super::Taken {
            frame: f, refined, ..
        } = self.shared.review.take(stream, index, false)?;
        let r = refined.as_deref();
        match format {
            FrameExport::Png => export::frame_png(&f, r),
            FrameExport::Exr => export::frame_exr(&f, r),
        }
    }

    /// Frames `from..=to` (default: the whole ring) as one file, one export at a time.
    pub fn export_range(
        &self,
        stream: &str,
        from: Option<usize>,
        to: Option<usize>,
        format: RangeExport,
    ) -> Result<Vec<u8>, ReviewError> {
        let encode = match format {
            RangeExport::SeqNrrd => export::sequence,
            RangeExport::PngTar => export::png_tar,
        };
        self.known(stream)?;
        let review = &self.shared.review;
        review.exclusive(|| {
            let frames: Vec<CineFrame> = review.range(stream, from, to)?;
            encode(&frames, from.unwrap_or(0))
        })
    }

    /// Keeps `stream`'s live planes coming while the subscription lives (a dashboard asked).
    /// `None` for a stream the server does not have (yet): a client naming streams cannot
    /// make review state for streams that never sent a volume.
    pub fn subscribe_planes(&self, stream: &str) -> Option<PlaneSubscription> {
        self.known(stream).ok()?;
        self.shared.review.add_ws_interest(stream, 1);
        Some(PlaneSubscription {
            shared: self.shared.clone(),
            stream: stream.to_owned(),
        })
    }
}

/// The formats one frame exports as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameExport {
    Png,
    Exr,
}

/// The formats a range of the ring exports as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RangeExport {
    /// A `.seq.nrrd` of the frames' volumes.
    SeqNrrd,
    /// A tar of the frames' PNGs with `index.json`.
    PngTar,
}

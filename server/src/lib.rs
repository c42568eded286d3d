//! The streaming server: ingest, latest-wins hand-off, render loop, deadline tracking,
//! the slice-distance controller and publish.

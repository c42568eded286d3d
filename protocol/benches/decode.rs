//! Decode throughput, CRC included, for 128³ and 256³ u8 volumes in both wire formats, and the
//! checksums alone over 16 MiB (`crc` one-table, `crc` slice-by-16, `crc-fast` SIMD) to show why
//! the codecs use `crc-fast`.
//!
//! `cargo bench -p protocol --bench decode`; criterion prints `thrpt` in GB/s (decimal: 10⁹
//! bytes of encoded frame per second). As in a server, the receive buffer lives on (it is
//! refilled with the encoded bytes before each iteration, untimed) and each decoded volume is
//! dropped after use, so the allocator can hand the same memory back; only the decode is timed.

use std::time::{Duration, Instant};

use bytes::BytesMut;
use crc::{CRC_32_ISCSI, CRC_64_ECMA_182, Crc, Table};
use criterion::{Criterion, Throughput};
use protocol::{Limits, Volume, Voxels, igtl, native};

fn volume(n: u32) -> Volume {
    let count = (n as usize).pow(3);
    let voxels = (0..count).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8);
    let mut v = Volume::new([n; 3], Voxels::U8(voxels.collect())).expect("valid volume");
    v.stream = "bench".into();
    v.spacing = [0.3, 0.3, 0.25];
    v
}

/// Times `decode` alone over `iters` refills of one long-lived buffer with `bytes`.
fn timed<T>(bytes: &BytesMut, iters: u64, decode: impl Fn(&mut BytesMut) -> T) -> Duration {
    let mut total = Duration::ZERO;
    let mut buf = BytesMut::with_capacity(bytes.len());
    for _ in 0..iters {
        buf.clear();
        buf.extend_from_slice(bytes);
        let start = Instant::now();
        let out = decode(&mut buf);
        total += start.elapsed();
        drop(std::hint::black_box(out));
    }
    total
}

/// Like [`timed`], but with a fresh receive buffer per iteration: the allocation pattern of a
/// decoder whose buffers come and go. Whether the allocator then hands back warm memory or maps
/// fresh pages (a page fault per 4 KiB on first touch) varies; this case shows the spread.
fn timed_fresh<T>(bytes: &BytesMut, iters: u64, decode: impl Fn(&mut BytesMut) -> T) -> Duration {
    let mut total = Duration::ZERO;
    for _ in 0..iters {
        let mut buf = bytes.clone();
        let start = Instant::now();
        let out = decode(&mut buf);
        total += start.elapsed();
        drop(std::hint::black_box(out));
    }
    total
}

/// `v` as one native frame.
fn native_frame(v: &Volume) -> BytesMut {
    let mut frame = BytesMut::new();
    native::encode(&native::NativeMessage::Volume(v.clone()), &mut frame).expect("encode");
    frame
}

fn bench(c: &mut Criterion) {
    let limits = Limits::default();
    let decode_native = |buf: &mut BytesMut| {
        native::decode(buf, &limits)
            .expect("decode")
            .expect("frame")
    };
    let mut group = c.benchmark_group("decode");
    group.sample_size(20);
    for n in [128u32, 256] {
        let v = volume(n);

        let frame = native_frame(&v);
        group.throughput(Throughput::BytesDecimal(frame.len() as u64));
        group.bench_function(format!("native {n}^3 u8"), |b| {
            b.iter_custom(|iters| timed(&frame, iters, decode_native))
        });

        let mut msg = BytesMut::new();
        igtl::encode(
            &igtl::Message::Image(v.clone()),
            "bench",
            0,
            igtl::HeaderVersion::V1,
            &mut msg,
        )
        .expect("encode");
        group.throughput(Throughput::BytesDecimal(msg.len() as u64));
        group.bench_function(format!("openigtlink {n}^3 u8"), |b| {
            b.iter_custom(|iters| {
                timed(&msg, iters, |buf| {
                    igtl::decode(buf, &limits)
                        .expect("decode")
                        .expect("message")
                })
            })
        });
    }
    // Fresh buffers per iteration, 256³ only.
    let frame = native_frame(&volume(256));
    group.throughput(Throughput::BytesDecimal(frame.len() as u64));
    group.bench_function("native 256^3 u8, fresh buffers", |b| {
        b.iter_custom(|iters| timed_fresh(&frame, iters, decode_native))
    });
    group.finish();

    let data: Vec<u8> = volume(256).voxels_u8();
    let mut group = c.benchmark_group("checksum");
    group.sample_size(20);
    group.throughput(Throughput::BytesDecimal(data.len() as u64));
    let c32_1 = Crc::<u32, Table<1>>::new(&CRC_32_ISCSI);
    let c32_16 = Crc::<u32, Table<16>>::new(&CRC_32_ISCSI);
    let c64_1 = Crc::<u64, Table<1>>::new(&CRC_64_ECMA_182);
    let c64_16 = Crc::<u64, Table<16>>::new(&CRC_64_ECMA_182);
    group.bench_function("crc32c table1", |b| b.iter(|| c32_1.checksum(&data)));
    group.bench_function("crc32c table16", |b| b.iter(|| c32_16.checksum(&data)));
    group.bench_function("crc64 table1", |b| b.iter(|| c64_1.checksum(&data)));
    group.bench_function("crc64 table16", |b| b.iter(|| c64_16.checksum(&data)));
    group.bench_function("crc32c crc-fast", |b| {
        b.iter(|| protocol::checksum::crc32c(&data))
    });
    group.bench_function("crc64 crc-fast", |b| {
        b.iter(|| protocol::checksum::crc64_igtl(&data))
    });
    group.finish();
}

trait VoxelsU8 {
    fn voxels_u8(self) -> Vec<u8>;
}

impl VoxelsU8 for Volume {
    fn voxels_u8(self) -> Vec<u8> {
        match self.voxels {
            Voxels::U8(v) => v,
            _ => unreachable!("bench volumes are u8"),
        }
    }
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    bench(&mut c);
    c.final_summary();
}

//! GPU-side timing with timestamp queries (for benches and logs).
//!
//! A [`GpuTimer`] owns a query set of `2 · passes` timestamps: pass `k` writes its beginning to
//! query `2k` and its end to `2k + 1` (`timestamp_writes` on the compute pass). After
//! [`GpuTimer::resolve`] is recorded and submitted, [`GpuTimer::read_secs`] reads the ticks back
//! and converts them with `queue.get_timestamp_period()` (nanoseconds per tick) to seconds.
//!
//! Timers exist only when the device has `Features::TIMESTAMP_QUERY`
//! ([`GpuTimer::new`] returns None otherwise); wall-clock time is the caller's fallback.

use super::buffer::read_bytes;
use super::context::GpuContext;
use super::error::GpuError;

/// Nanoseconds per second.
const NANOS_PER_SEC: f64 = 1e9;
/// Timestamps per timed pass (beginning and end).
const QUERIES_PER_PASS: u32 = 2;

/// Timestamp queries around up to `passes` compute passes.
#[derive(Debug)]
pub struct GpuTimer {
    label: String,
    query_set: wgpu::QuerySet,
    resolve_buffer: wgpu::Buffer,
    passes: u32,
    period_ns: f64,
}

impl GpuTimer {
    /// A timer for `passes` passes, or None without `TIMESTAMP_QUERY` or when `passes` is 0.
    pub fn new(ctx: &GpuContext, label: &str, passes: u32) -> Option<Self> {
        if passes == 0 || !ctx.has_features(wgpu::Features::TIMESTAMP_QUERY) {
            return None;
        }
        let count = passes.checked_mul(QUERIES_PER_PASS)?;
        let query_set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some(&format!("qs:{label}")),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let size = u64::from(count) * u64::from(wgpu::QUERY_SIZE);
        let resolve_buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(&format!("timestamps:{label}")),
            size: size.next_multiple_of(wgpu::QUERY_RESOLVE_BUFFER_ALIGNMENT),
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        Some(Self {
            label: label.to_string(),
            query_set,
            resolve_buffer,
            passes,
            period_ns: f64::from(ctx.queue.get_timestamp_period()),
        })
    }

    /// Number of passes this timer can time.
    pub fn passes(&self) -> u32 {
        self.passes
    }

    /// The `timestamp_writes` for pass `pass` (None when out of range).
    pub fn pass_writes(&self, pass: u32) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        (pass < self.passes).then(|| wgpu::ComputePassTimestampWrites {
            query_set: &self.query_set,
            beginning_of_pass_write_index: Some(pass * QUERIES_PER_PASS),
            end_of_pass_write_index: Some(pass * QUERIES_PER_PASS + 1),
        })
    }

    /// Records the query resolve; call after the timed passes, before `submit`.
    pub fn resolve(&self, encoder: &mut wgpu::CommandEncoder) {
        encoder.resolve_query_set(
            &self.query_set,
            0..self.passes * QUERIES_PER_PASS,
            &self.resolve_buffer,
            0,
        );
    }

    /// Durations of the passes in seconds (blocking readback). A pass that was not run reads as
    /// whatever the queries held (0 after creation).
    pub fn read_secs(&self, ctx: &GpuContext) -> Result<Vec<f64>, GpuError> {
        let size = u64::from(self.passes * QUERIES_PER_PASS) * u64::from(wgpu::QUERY_SIZE);
        let bytes = read_bytes(ctx, &self.label, &self.resolve_buffer, size)?;
        let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&bytes);
        Ok(ticks
            .chunks_exact(QUERIES_PER_PASS as usize)
            .map(|c| c[1].saturating_sub(c[0]) as f64 * self.period_ns / NANOS_PER_SEC)
            .collect())
    }
}

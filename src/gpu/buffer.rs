//! Typed GPU buffers: storage arrays of `T: Pod` and uniform params structs.
//!
//! - [`GpuBuffer<T>`] is a storage buffer of `len` elements of `T` (usage
//!   `STORAGE | COPY_SRC | COPY_DST` plus whatever the caller adds). Its size is checked against
//!   `max_storage_buffer_binding_size` and `max_buffer_size` at creation, so an oversized
//!   binding fails early with [`GpuError::BufferTooLarge`] instead of deep inside wgpu.
//! - Element layout must match the WGSL array stride: mirror structs live in
//!   [`super::gpu_data`] and are checked by `tests/struct_layout.rs`.
//! - Allocation sizes are rounded up to [`wgpu::COPY_BUFFER_ALIGNMENT`] (4 bytes) and are at
//!   least [`MIN_BUFFER_SIZE_BYTES`], so empty or odd-sized arrays still bind and copy.
//! - [`GpuBuffer::read`] copies into a `MAP_READ` staging buffer, maps it and blocks on
//!   `device.poll` until the copy is done.

use super::context::GpuContext;
use super::error::GpuError;
use bytemuck::Pod;
use std::marker::PhantomData;
use wgpu::util::DeviceExt;

/// Smallest allocation, bytes (a zero-sized binding is invalid in WebGPU).
pub const MIN_BUFFER_SIZE_BYTES: u64 = 16;

fn padded_size(bytes: u64) -> u64 {
    let align = wgpu::COPY_BUFFER_ALIGNMENT;
    bytes
        .div_ceil(align)
        .saturating_mul(align)
        .max(MIN_BUFFER_SIZE_BYTES)
}

/// Pads `bytes` with zeros to [`padded_size`] of its length.
fn padded_bytes(bytes: &[u8]) -> std::borrow::Cow<'_, [u8]> {
    let target = padded_size(bytes.len() as u64) as usize;
    if target == bytes.len() {
        std::borrow::Cow::Borrowed(bytes)
    } else {
        let mut v = Vec::with_capacity(target);
        v.extend_from_slice(bytes);
        v.resize(target, 0);
        std::borrow::Cow::Owned(v)
    }
}

/// Checks `size_bytes` against one device limit.
pub fn check_size(
    label: &str,
    size_bytes: u64,
    limit_name: &'static str,
    limit_bytes: u64,
) -> Result<(), GpuError> {
    if size_bytes > limit_bytes {
        Err(GpuError::BufferTooLarge {
            label: label.to_string(),
            size_bytes,
            limit_name,
            limit_bytes,
        })
    } else {
        Ok(())
    }
}

fn check_storage_size(ctx: &GpuContext, label: &str, size_bytes: u64) -> Result<(), GpuError> {
    let limits = ctx.limits();
    check_size(
        label,
        size_bytes,
        "max_storage_buffer_binding_size",
        limits.max_storage_buffer_binding_size,
    )?;
    check_size(label, size_bytes, "max_buffer_size", limits.max_buffer_size)
}

/// Reads `size_bytes` bytes of `buffer` back to the host (blocking).
pub fn read_bytes(
    ctx: &GpuContext,
    label: &str,
    buffer: &wgpu::Buffer,
    size_bytes: u64,
) -> Result<Vec<u8>, GpuError> {
    let copy_size = padded_size(size_bytes).min(buffer.size());
    let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(&format!("staging:{label}")),
        size: copy_size,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    ctx.scoped(label, || {
        let mut encoder = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some(&format!("readback:{label}")),
            });
        encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, copy_size);
        ctx.queue.submit([encoder.finish()]);
    })?;
    let (tx, rx) = std::sync::mpsc::channel();
    staging.map_async(wgpu::MapMode::Read, .., move |r| {
        // The receiver outlives the poll below; a failed send only means nobody listens.
        let _ = tx.send(r);
    });
    ctx.wait_idle(label)?;
    let readback_err = |message: String| GpuError::Readback {
        label: label.to_string(),
        message,
    };
    match rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(readback_err(format!("map_async failed: {e}"))),
        Err(_) => return Err(readback_err("map_async callback never ran".to_string())),
    }
    let out = {
        let view = staging
            .get_mapped_range(..)
            .map_err(|e| readback_err(format!("get_mapped_range failed: {e}")))?;
        let n = (size_bytes as usize).min(view.len());
        view[..n].to_vec()
    };
    staging.unmap();
    Ok(out)
}

/// A storage buffer holding `len` elements of `T`.
#[derive(Debug)]
pub struct GpuBuffer<T: Pod> {
    buffer: wgpu::Buffer,
    len: usize,
    label: String,
    _marker: PhantomData<T>,
}

impl<T: Pod> GpuBuffer<T> {
    fn usages(extra: wgpu::BufferUsages) -> wgpu::BufferUsages {
        wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST
            | extra
    }

    fn byte_len(len: usize) -> u64 {
        (len as u64).saturating_mul(std::mem::size_of::<T>() as u64)
    }

    /// Uploads `data`; `usage` adds to `STORAGE | COPY_SRC | COPY_DST`.
    pub fn from_slice(
        ctx: &GpuContext,
        label: &str,
        data: &[T],
        usage: wgpu::BufferUsages,
    ) -> Result<Self, GpuError> {
        check_storage_size(ctx, label, Self::byte_len(data.len()))?;
        let contents = padded_bytes(bytemuck::cast_slice(data));
        let buffer = ctx.scoped(label, || {
            ctx.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents: &contents,
                    usage: Self::usages(usage),
                })
        })?;
        Ok(Self {
            buffer,
            len: data.len(),
            label: label.to_string(),
            _marker: PhantomData,
        })
    }

    /// A zero-filled buffer of `len` elements.
    pub fn zeroed(ctx: &GpuContext, label: &str, len: usize) -> Result<Self, GpuError> {
        Self::zeroed_with_usage(ctx, label, len, wgpu::BufferUsages::empty())
    }

    /// A zero-filled buffer of `len` elements with extra usages.
    pub fn zeroed_with_usage(
        ctx: &GpuContext,
        label: &str,
        len: usize,
        usage: wgpu::BufferUsages,
    ) -> Result<Self, GpuError> {
        let size_bytes = Self::byte_len(len);
        check_storage_size(ctx, label, size_bytes)?;
        // wgpu zero-initialises new buffers.
        let buffer = ctx.scoped(label, || {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: padded_size(size_bytes),
                usage: Self::usages(usage),
                mapped_at_creation: false,
            })
        })?;
        Ok(Self {
            buffer,
            len,
            label: label.to_string(),
            _marker: PhantomData,
        })
    }

    /// Overwrites the whole buffer; `data.len()` must equal [`Self::len`].
    pub fn write(&self, ctx: &GpuContext, data: &[T]) -> Result<(), GpuError> {
        if data.len() != self.len {
            return Err(GpuError::LengthMismatch {
                label: self.label.clone(),
                expected: self.len,
                got: data.len(),
            });
        }
        if data.is_empty() {
            return Ok(());
        }
        let bytes = padded_bytes(bytemuck::cast_slice(data));
        ctx.scoped(&self.label, || {
            ctx.queue.write_buffer(&self.buffer, 0, &bytes);
        })
    }

    /// Reads the buffer back (blocking).
    pub fn read(&self, ctx: &GpuContext) -> Result<Vec<T>, GpuError> {
        if self.len == 0 {
            return Ok(Vec::new());
        }
        let bytes = read_bytes(ctx, &self.label, &self.buffer, self.size_bytes())?;
        if bytes.len() as u64 != self.size_bytes() {
            return Err(GpuError::Readback {
                label: self.label.clone(),
                message: format!("got {} bytes, expected {}", bytes.len(), self.size_bytes()),
            });
        }
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the buffer holds no elements.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Size of the elements in bytes (`len · size_of::<T>()`, without allocation padding).
    pub fn size_bytes(&self) -> u64 {
        Self::byte_len(self.len)
    }

    /// The wgpu buffer.
    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }

    /// The label.
    pub fn label(&self) -> &str {
        &self.label
    }
}

/// A uniform buffer holding one params struct `T` (a [`super::gpu_data`] mirror).
#[derive(Debug)]
pub struct UniformBuffer<T: Pod> {
    buffer: wgpu::Buffer,
    label: String,
    _marker: PhantomData<T>,
}

impl<T: Pod> UniformBuffer<T> {
    /// Uploads `value`.
    pub fn new(ctx: &GpuContext, label: &str, value: &T) -> Result<Self, GpuError> {
        let size_bytes = std::mem::size_of::<T>() as u64;
        check_size(
            label,
            size_bytes,
            "max_uniform_buffer_binding_size",
            ctx.limits().max_uniform_buffer_binding_size,
        )?;
        let contents = padded_bytes(bytemuck::bytes_of(value));
        let buffer = ctx.scoped(label, || {
            ctx.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents: &contents,
                    usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                })
        })?;
        Ok(Self {
            buffer,
            label: label.to_string(),
            _marker: PhantomData,
        })
    }

    /// Overwrites the value.
    pub fn write(&self, ctx: &GpuContext, value: &T) -> Result<(), GpuError> {
        let bytes = padded_bytes(bytemuck::bytes_of(value));
        ctx.scoped(&self.label, || {
            ctx.queue.write_buffer(&self.buffer, 0, &bytes);
        })
    }

    /// The wgpu buffer.
    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }

    /// The label.
    pub fn label(&self) -> &str {
        &self.label
    }
}

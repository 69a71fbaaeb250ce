//! The pipeline and bind-group-layout cache: one compiled pipeline per kernel key, one layout per
//! list of binding kinds.

use std::rc::Rc;

use super::device::Gpu;
use super::recorder::Access;
use super::shaders::{KernelKey, ShaderSource};

pub(super) struct Pipeline {
    pub(super) pipeline: wgpu::ComputePipeline,
    pub(super) layout: Rc<wgpu::BindGroupLayout>,
}

impl Gpu {
    /// Pipelines created so far (each compiled by the driver; on lavapipe each of the unrolled
    /// GEMMs keeps several MB resident, so `bench infer` prints how many a forward pass made).
    pub fn pipeline_count(&self) -> usize {
        self.pipelines.borrow().len()
    }

    /// The keys of the pipelines created so far (the catalog test checks them against
    /// `kernels::catalog`).
    pub fn pipeline_keys(&self) -> Vec<KernelKey> {
        self.pipelines.borrow().keys().cloned().collect()
    }

    /// Pipelines created so far from one shader file (`shaders/<file>.wgsl`).
    pub fn pipeline_count_of(&self, file: &str) -> usize {
        self.pipelines.borrow().keys().filter(|k| k.file == file).count()
    }

    pub(super) fn layout_for(&self, access: &[(u32, Access)]) -> Rc<wgpu::BindGroupLayout> {
        if let Some(l) = self.layouts.borrow().get(access) {
            return l.clone();
        }
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for &(binding, a) in access {
            let ty = match a {
                Access::Read | Access::ReadWrite => wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: a == Access::Read },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                Access::TextureRead => wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                Access::TextureWrite => wgpu::BindingType::StorageTexture {
                    access: wgpu::StorageTextureAccess::WriteOnly,
                    format: self.precision.texture_format(),
                    view_dimension: wgpu::TextureViewDimension::D2,
                },
            };
            entries.push(wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty,
                count: None,
            });
        }
        let layout = Rc::new(
            self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: None, entries: &entries }),
        );
        self.layouts.borrow_mut().insert(access.to_vec(), layout.clone());
        layout
    }

    pub(super) fn pipeline(&self, key: &KernelKey, access: &[(u32, Access)]) -> Rc<Pipeline> {
        if let Some(p) = self.pipelines.borrow().get(key) {
            return p.clone();
        }
        let source: ShaderSource = key.source();
        let desc = wgpu::ShaderModuleDescriptor {
            label: Some(key.entry),
            source: wgpu::ShaderSource::Wgsl(self.precision.shader_text(source.text).into()),
        };
        let module = self.device.create_shader_module(desc);
        let layout = self.layout_for(access);
        let pl = self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(key.entry),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(key.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &[],
                // The zero-initialisation polyfill is slow (wgpu issue 5508) and no kernel reads
                // workgroup memory before writing it.
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        let p = Rc::new(Pipeline { pipeline, layout });
        self.pipelines.borrow_mut().insert(key.clone(), p.clone());
        p
    }
}

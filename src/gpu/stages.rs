//! The rasterizer and the TSDF integration on the device a session chose: the CPU
//! functions, or the GPU kernels with their device-resident state.

use super::{ComputeDevice, GpuContext, GpuIntegrator, GpuMesher, GpuRasterizer, ReadBack, rasterize::GpuScene};
use crate::camera::Camera;
use crate::error::Result;
use crate::fusion::{BlockKey, IncrementalMesher, IntegrationReport, MeshSettings, Tsdf};
use crate::render::{RenderOutput, RenderSettings, render};
use crate::scene::GaussianScene;
use std::sync::Arc;

/// Opens the shared GPU context and says which adapter runs the work.
fn open(stage: &str) -> Result<Arc<GpuContext>> {
    let ctx = GpuContext::shared()?;
    tracing::info!("{stage} on the GPU: {}", ctx.describe());
    Ok(ctx)
}

/// Renders priors of one scene on a device. On the GPU the scene is uploaded on the
/// first render after [`SceneRenderer::set_scene`] and stays there.
pub struct SceneRenderer {
    scene: Option<Arc<GaussianScene>>,
    gpu: Option<(GpuRasterizer, Option<GpuScene>)>,
}

impl SceneRenderer {
    /// A renderer with no scene; `Wgpu` fails when no adapter opens or the shaders do not
    /// compile (the error names the adapters found).
    pub fn new(device: ComputeDevice) -> Result<Self> {
        let gpu = match device {
            ComputeDevice::Cpu => None,
            ComputeDevice::Wgpu => Some((GpuRasterizer::new(open("rendering")?)?, None)),
        };
        Ok(SceneRenderer { scene: None, gpu })
    }

    pub fn device(&self) -> ComputeDevice {
        if self.gpu.is_some() { ComputeDevice::Wgpu } else { ComputeDevice::Cpu }
    }

    /// Sets (or replaces) the scene rendered.
    pub fn set_scene(&mut self, scene: Arc<GaussianScene>) {
        self.scene = Some(scene);
        if let Some((_, uploaded)) = self.gpu.as_mut() {
            *uploaded = None;
        }
    }

    pub fn scene(&self) -> Option<&Arc<GaussianScene>> {
        self.scene.as_ref()
    }

    /// Renders the scene from `camera`; `None` when no scene was set.
    pub fn render(&mut self, camera: &Camera, settings: &RenderSettings) -> Result<Option<RenderOutput>> {
        let Some(scene) = self.scene.as_ref() else { return Ok(None) };
        match self.gpu.as_mut() {
            None => Ok(Some(render(scene, camera, settings))),
            Some((raster, uploaded)) => {
                if uploaded.is_none() {
                    *uploaded = Some(raster.upload(scene)?);
                }
                raster.render(uploaded.as_ref().expect("uploaded above"), camera, settings).map(Some)
            }
        }
    }
}

/// TSDF integration and marching cubes on a device.
pub enum VolumeIntegrator {
    /// [`Tsdf::integrate`] and [`IncrementalMesher::update`].
    Cpu,
    /// [`GpuIntegrator`] (voxels resident on the GPU, read back on demand:
    /// [`VolumeIntegrator::download`]) and [`GpuMesher`] (marching cubes on the same
    /// voxels; only triangles come back).
    Wgpu(Box<(GpuIntegrator, GpuMesher)>),
}

impl VolumeIntegrator {
    pub fn new(device: ComputeDevice) -> Result<Self> {
        Ok(match device {
            ComputeDevice::Cpu => VolumeIntegrator::Cpu,
            ComputeDevice::Wgpu => {
                let ctx = open("TSDF integration and marching cubes")?;
                let mut pool = GpuIntegrator::new(ctx.clone())?;
                pool.set_read_back(ReadBack::OnDemand);
                VolumeIntegrator::Wgpu(Box::new((pool, GpuMesher::new(ctx)?)))
            }
        })
    }

    /// Integrates one view with optional per-pixel weights (see [`Tsdf::integrate_weighted`]:
    /// same checks, same report; `None` is [`Tsdf::integrate`]).
    pub fn integrate(
        &mut self,
        tsdf: &mut Tsdf,
        camera: &Camera,
        depth: &[f32],
        weight: Option<&[f32]>,
        color: Option<&[f32]>,
        free_space: crate::fusion::FreeSpace,
    ) -> Result<IntegrationReport> {
        match (self, free_space) {
            (VolumeIntegrator::Cpu, crate::fusion::FreeSpace::Band) => tsdf.integrate_weighted(camera, depth, weight, color),
            (VolumeIntegrator::Cpu, crate::fusion::FreeSpace::Carve) => tsdf.integrate_carving(camera, depth, weight, color),
            (VolumeIntegrator::Wgpu(g), _) => g.0.integrate_view(tsdf, camera, depth, weight, color, free_space),
        }
    }

    /// Makes `tsdf`'s voxels (on the CPU) equal the device's: call before reading or
    /// changing them on the CPU (a regrid, an export). A no-op on the CPU.
    pub fn download(&mut self, tsdf: &mut Tsdf) -> Result<()> {
        match self {
            VolumeIntegrator::Cpu => Ok(()),
            VolumeIntegrator::Wgpu(g) => g.0.download(tsdf),
        }
    }

    /// The volume was replaced on the CPU (a reset): the device forgets its copy.
    pub fn forget(&mut self) {
        if let VolumeIntegrator::Wgpu(g) = self {
            g.0.forget();
        }
    }

    /// Re-meshes `blocks` of `tsdf` into `mesher` (see [`IncrementalMesher::update`]).
    /// A GPU that fails here (a lost device, out of memory) is reported and the blocks
    /// are meshed on the CPU instead, from the voxels read back (if the device still
    /// answers; else from the CPU's last copy).
    pub fn remesh(&mut self, tsdf: &mut Tsdf, mesher: &mut IncrementalMesher, blocks: &[BlockKey], settings: &MeshSettings) {
        match self {
            VolumeIntegrator::Cpu => {
                mesher.update(tsdf, blocks, settings);
            }
            VolumeIntegrator::Wgpu(g) => {
                let (pool, mc) = &mut **g;
                match mc.mesh(pool, tsdf, blocks, settings) {
                    Ok(meshes) => {
                        mesher.apply(meshes);
                    }
                    Err(e) => {
                        tracing::warn!("marching cubes on the GPU failed, meshing {} block(s) on the CPU: {e}", blocks.len());
                        if let Err(d) = pool.download(tsdf) {
                            tracing::warn!("{d}");
                        }
                        mesher.update(tsdf, blocks, settings);
                    }
                }
            }
        }
    }

    /// Meshes every block of `tsdf` from scratch (see [`IncrementalMesher::full`]).
    pub fn mesh_all(&mut self, tsdf: &mut Tsdf, settings: &MeshSettings) -> IncrementalMesher {
        let mut m = IncrementalMesher::new();
        self.remesh(tsdf, &mut m, &tsdf.block_keys(), settings);
        m
    }
}

#!/usr/bin/env python3
"""The peer rows of the renderer benchmark: renders a raw u8 volume with VTK's shadowed GPU ray
caster (vtkGPUVolumeRayCastMapper with volumetric scattering, i.e. volumetric shadows) and its
CPU fixed-point ray caster (vtkFixedPointVolumeRayCastMapper, unshaded), offscreen, at the same
viewport, sample distance and transfer function (the `myocardium` preset) as our row, and prints
one line per renderer: `name<TAB>seconds per frame` (median of --frames after a warm-up).

Needs `pip install vtk numpy`. Called by `cargo bench -p renderer --bench render`.
"""
import argparse
import statistics
import sys
import time


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--raw", required=True)
    ap.add_argument("--dims", required=True, help="x,y,z")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--sample-distance", type=float, default=0.5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=3)
    a = ap.parse_args()
    try:
        import numpy as np
        import vtk
        from vtk.util import numpy_support
    except ImportError as e:
        sys.exit(f"vtk/numpy not installed ({e}): pip install vtk numpy")

    vtk.vtkObject.GlobalWarningDisplayOff()
    vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_OFF)
    nx, ny, nz = (int(v) for v in a.dims.split(","))
    data = np.fromfile(a.raw, dtype=np.uint8)
    if data.size != nx * ny * nz:
        sys.exit(f"{a.raw}: {data.size} bytes, expected {nx * ny * nz}")
    img = vtk.vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(1, 1, 1)
    arr = numpy_support.numpy_to_vtk(data, deep=True, array_type=vtk.VTK_UNSIGNED_CHAR)
    img.GetPointData().SetScalars(arr)

    # The `myocardium` preset: (s, colour, opacity of a 1-voxel segment).
    points = [
        (0.0, (0.0, 0.0, 0.0), 0.0),
        (0.3, (0.6, 0.1, 0.08), 0.0),
        (0.55, (0.85, 0.3, 0.22), 0.6),
        (1.0, (1.0, 0.75, 0.6), 0.9),
    ]
    ctf = vtk.vtkColorTransferFunction()
    otf = vtk.vtkPiecewiseFunction()
    for s, c, o in points:
        ctf.AddRGBPoint(s * 255.0, *c)
        otf.AddPoint(s * 255.0, o)

    def prop(shade):
        p = vtk.vtkVolumeProperty()
        p.SetColor(ctf)
        p.SetScalarOpacity(otf)
        p.SetScalarOpacityUnitDistance(1.0)
        p.SetInterpolationTypeToLinear()
        p.SetShade(shade)
        p.SetAmbient(0.2)
        p.SetDiffuse(0.8)
        p.SetSpecular(0.0)
        return p

    def run(mapper, property_, name):
        vol = vtk.vtkVolume()
        vol.SetMapper(mapper)
        vol.SetProperty(property_)
        ren = vtk.vtkRenderer()
        ren.AddVolume(vol)
        ren.SetBackground(0, 0, 0)
        light = vtk.vtkLight()
        light.SetLightTypeToSceneLight()
        light.SetPosition(-0.4 * 1000, 0.5 * 1000, 0.77 * 1000)
        light.SetFocalPoint(0, 0, 0)
        ren.AddLight(light)
        win = vtk.vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetSize(a.size, a.size)
        win.AddRenderer(ren)
        cam = ren.GetActiveCamera()
        cam.ParallelProjectionOn()
        ren.ResetCamera()
        cam.Azimuth(90)
        cam.Elevation(20)
        cam.OrthogonalizeViewUp()
        radius = 0.5 * (nx * nx + ny * ny + nz * nz) ** 0.5
        cam.SetParallelScale(radius / 1.35)
        win.Render()  # warm-up: shader compilation, texture upload
        times = []
        for i in range(a.frames):
            cam.Azimuth(0.01)  # a new view each frame, so nothing is cached
            t0 = time.perf_counter()
            win.Render()
            times.append(time.perf_counter() - t0)
        renderer_info = win.ReportCapabilities().splitlines()
        gl = next((l.split(":", 1)[1].strip() for l in renderer_info if "OpenGL renderer" in l), "")
        print(f"{name}{f' ({gl})' if gl and 'GPU' in name else ''}\t{statistics.median(times):.6f}")

    gpu = vtk.vtkGPUVolumeRayCastMapper()
    gpu.SetInputData(img)
    gpu.SetAutoAdjustSampleDistances(0)
    gpu.SetSampleDistance(a.sample_distance)
    gpu.SetVolumetricScatteringBlending(2.0)  # 2: volumetric shadows only
    gpu.SetGlobalIlluminationReach(1.0)
    run(gpu, prop(True), "VTK vtkGPUVolumeRayCastMapper, volumetric shadows")

    vtk.vtkMultiThreader.SetGlobalMaximumNumberOfThreads(a.threads)
    cpu = vtk.vtkFixedPointVolumeRayCastMapper()
    cpu.SetInputData(img)
    cpu.SetAutoAdjustSampleDistances(0)
    cpu.SetSampleDistance(a.sample_distance)
    cpu.SetImageSampleDistance(1.0)
    cpu.SetNumberOfThreads(a.threads)
    run(cpu, prop(False), f"VTK vtkFixedPointVolumeRayCastMapper, unshaded, {a.threads} threads")


if __name__ == "__main__":
    main()

//! Every file in `shaders/` parses and validates with naga (no GPU needed), is compiled into the
//! library, and agrees with the Rust twin's constants.

use std::path::Path;

use vm_engine::kernels::{self, contact, distances, dp3, kinematics, memcopy, multilateration, raster, sdf};

fn shader_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

fn parse(name: &str, source: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(source)
        .unwrap_or_else(|err| panic!("{name}: parse error:\n{}", err.emit_to_string(source)));
    let mut validator =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all());
    if let Err(err) = validator.validate(&module) {
        panic!("{name}: validation error:\n{}", err.emit_to_string(source));
    }
    module
}

/// The value of `const NAME: u32 = …;` in `module`.
fn u32_constant(module: &naga::Module, name: &str) -> u32 {
    let (_, constant) = module
        .constants
        .iter()
        .find(|(_, c)| c.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("no constant {name} in the shader"));
    match module.global_expressions[constant.init] {
        naga::Expression::Literal(naga::Literal::U32(value)) => value,
        ref other => panic!("{name} is not a u32 literal: {other:?}"),
    }
}

#[test]
fn shaders_every_file_validates_with_naga() {
    let mut count = 0;
    for entry in std::fs::read_dir(shader_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            let source = std::fs::read_to_string(&path).unwrap();
            let _ = parse(&path.display().to_string(), &source);
            count += 1;
        }
    }
    assert!(count >= 2, "found {count} shaders");
}

#[test]
fn shaders_on_disk_are_the_ones_compiled_in() {
    let mut on_disk: Vec<String> = std::fs::read_dir(shader_dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".wgsl"))
        .collect();
    on_disk.sort();
    let mut compiled: Vec<String> = kernels::SHADERS.iter().map(|s| s.name.to_string()).collect();
    compiled.sort();
    assert_eq!(on_disk, compiled, "every shader needs a Rust twin listed in kernels::SHADERS");
    for shader in kernels::SHADERS {
        let disk = std::fs::read_to_string(shader_dir().join(shader.name)).unwrap();
        assert_eq!(disk, shader.wgsl, "{}: compiled-in text differs from the file", shader.name);
    }
}

#[test]
fn shaders_constants_match_their_cpu_twins() {
    let module = parse("distances.wgsl", distances::gpu::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), distances::WORKGROUP_SIZE);
    assert_eq!(u32_constant(&module, "TILE_LEN"), distances::TILE_LEN);
    let module = parse("kinematics.wgsl", kinematics::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), kinematics::WORKGROUP_SIZE);
    assert_eq!(u32_constant(&module, "POINTS_PER_INVOCATION"), kinematics::POINTS_PER_INVOCATION);
    let module = parse("raster.wgsl", raster::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), raster::WORKGROUP_SIZE);
    let module = parse("contact.wgsl", contact::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), contact::WORKGROUP_SIZE);
    let module = parse("memcopy.wgsl", memcopy::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), memcopy::WORKGROUP_SIZE);
    assert_eq!(u32_constant(&module, "VECTORS_PER_INVOCATION"), memcopy::VECTORS_PER_INVOCATION);
    let module = parse("sdf_sample.wgsl", sdf::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), sdf::WORKGROUP_SIZE);
    let module = parse("multilateration.wgsl", multilateration::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), multilateration::WORKGROUP_SIZE);
    let module = parse("dp3.wgsl", dp3::gpu::SHADER.wgsl);
    assert_eq!(u32_constant(&module, "WORKGROUP_SIZE"), dp3::gpu::WORKGROUP_SIZE);
    assert_eq!(u32_constant(&module, "POINT_TILE") as usize, dp3::POINT_TILE);
    assert_eq!(u32_constant(&module, "MAX_WIDTH") as usize, dp3::MAX_POINT_WIDTH);
}

#[test]
fn shaders_struct_layouts_match_the_rust_mirrors() {
    use std::mem::size_of;
    let cases: [(&vm_engine::gpu::ShaderSource, &[(&str, usize)]); 6] = [
        (
            &contact::SHADER,
            &[
                ("Params", size_of::<contact::Params>()),
                ("Span", size_of::<contact::Span>()),
                ("Contact", size_of::<contact::PointContact>()),
            ],
        ),
        (
            &distances::gpu::SHADER,
            &[
                ("Params", size_of::<distances::Params>()),
                ("MatrixItem", size_of::<distances::MatrixItem>()),
                ("NearestItem", size_of::<distances::NearestItem>()),
                ("Nearest", size_of::<distances::Nearest>()),
            ],
        ),
        (
            &kinematics::SHADER,
            &[
                ("Params", size_of::<kinematics::Params>()),
                ("KinematicJoint", size_of::<kinematics::KinematicJoint>()),
                ("LinkPose", size_of::<kinematics::LinkPose>()),
                ("PointOnLink", size_of::<kinematics::PointOnLink>()),
            ],
        ),
        (&raster::SHADER, &[("Params", size_of::<raster::Params>()), ("Instance", size_of::<raster::GpuInstance>())]),
        (
            &multilateration::SHADER,
            &[
                ("Params", size_of::<multilateration::Params>()),
                ("AnchorFrame", size_of::<multilateration::AnchorFrame>()),
                ("Item", size_of::<multilateration::Item>()),
            ],
        ),
        (&dp3::gpu::SHADER, &[("Op", size_of::<dp3::gpu::Op>())]),
    ];
    for (shader, structs) in cases {
        let module = parse(shader.name, shader.wgsl);
        let mut layouter = naga::proc::Layouter::default();
        layouter.update(module.to_ctx()).unwrap();
        for &(name, rust_size) in structs {
            let (handle, _) = module
                .types
                .iter()
                .find(|(_, t)| t.name.as_deref() == Some(name))
                .unwrap_or_else(|| panic!("{}: no struct {name}", shader.name));
            assert_eq!(layouter[handle].size as usize, rust_size, "{}: size of {name}", shader.name);
        }
    }
}

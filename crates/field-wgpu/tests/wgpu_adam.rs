//! Adam against `newton_field::Adam` over several steps with a decaying
//! rate: dense MLP updates and lazy table rows (random rows touched each
//! step, each with its own step count).
//!
//! Tolerance: parameters 1e-6 relative with a floor of 1e-2 (absolute 1e-8
//! on values of order 1: the update's sqrt and division may differ by an
//! ulp or two on the device, and a row's rate `f32(lr) · f32(corr)` from the
//! CPU's `f32(lr · corr)` by one); step counts exactly; gradients cleared.

mod common;

use common::{assert_close, rand, rand_vec};
use newton_field::GridConfig;
use newton_field::{Adam, AdamConfig, Field, FieldConfig, FieldGrads};
use newton_field_wgpu::kernels::{GpuAdam, Moments};

#[test]
fn wgpu_adam_steps_match_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_adam_steps_match_cpu");
    let cfg = FieldConfig {
        grid: GridConfig { levels: 3, features: 2, log2_table: 8, base_resolution: 2, top_resolution: 16 },
        density_width: 16,
        density_layers: 1,
        geo_features: 5,
        color_width: 16,
        color_layers: 1,
        proposal: None,
    };
    let mut field: Field<f32> = Field::new(cfg, seed).unwrap();
    field.table = rand_vec(seed, 1, field.table.len(), -1.0, 1.0);
    let config = AdamConfig { decay_steps: 5, ..AdamConfig::default() };
    let mut adam = Adam::new(config.clone(), &field);
    let mut grads = FieldGrads::new(&field);
    let f = field.grid.config.features;
    let rows = field.grid.total_rows;

    let mut gadam = GpuAdam::new(&gpu, config).unwrap();
    let table = gpu.upload_f32("table", &field.table);
    let dens = gpu.upload_f32("density", &field.density.params);
    let col = gpu.upload_f32("color", &field.color.params);
    let (mt, md, mc) = (
        Moments::new(&gpu, field.table.len()),
        Moments::new(&gpu, field.density.params.len()),
        Moments::new(&gpu, field.color.params.len()),
    );
    let (gt, gd, gc) = (
        gpu.zeros("gt", field.table.len()),
        gpu.zeros("gd", field.density.params.len()),
        gpu.zeros("gc", field.color.params.len()),
    );
    let touched = gpu.zeros("touched", rows);
    let row_steps = gpu.zeros("row steps", rows);

    for step in 0..8u64 {
        // A random third of the rows, with random gradients.
        let mut flags = vec![0u32; rows];
        let mut tg = vec![0.0f32; field.table.len()];
        for (l, level) in field.grid.levels.iter().enumerate() {
            for r in 0..level.rows {
                if rand(seed, 100 + step, (level.offset + r) as u64, 0.0, 1.0) < 0.33 {
                    grads.touched[l].touch(r as u32);
                    flags[level.offset + r] = 1;
                    for j in 0..f {
                        tg[(level.offset + r) * f + j] =
                            rand(seed, 200 + step, ((level.offset + r) * f + j) as u64, -1.0, 1.0);
                    }
                }
            }
        }
        grads.table.copy_from_slice(&tg);
        let dg = rand_vec(seed, 300 + step, field.density.params.len(), -1.0, 1.0);
        let cg = rand_vec(seed, 400 + step, field.color.params.len(), -1e-3, 1e-3);
        grads.density.copy_from_slice(&dg);
        grads.color.copy_from_slice(&cg);
        adam.step(&mut field, &mut grads);

        gpu.write_f32(&gt, 0, &tg);
        gpu.write_f32(&gd, 0, &dg);
        gpu.write_f32(&gc, 0, &cg);
        gpu.write_u32(&touched, 0, &flags);
        let rates = gadam.begin_step(&gpu);
        let mut enc = gpu.encoder();
        gadam.record_rows(&gpu, &mut enc, rates, rows, f, &table, &mt, &gt, &touched, &row_steps).unwrap();
        gadam.record_dense(&gpu, &mut enc, rates, &dens, &md, &gd).unwrap();
        gadam.record_dense(&gpu, &mut enc, rates, &col, &mc, &gc).unwrap();
        gpu.submit(enc).unwrap();

        assert_close(
            &format!("step {step}: table"),
            &gpu.read_f32(&table, field.table.len()).unwrap(),
            &field.table,
            1e-6,
            1e-2,
            seed,
        );
        assert_close(
            &format!("step {step}: density mlp"),
            &gpu.read_f32(&dens, field.density.params.len()).unwrap(),
            &field.density.params,
            1e-6,
            1e-2,
            seed,
        );
        assert_close(
            &format!("step {step}: colour mlp"),
            &gpu.read_f32(&col, field.color.params.len()).unwrap(),
            &field.color.params,
            1e-6,
            1e-2,
            seed,
        );
        let steps = gpu.read_u32(&row_steps, rows).unwrap();
        for (r, &k) in steps.iter().enumerate() {
            assert_eq!(k, u32::from(adam.row_steps(r)), "row {r} step count, step {step}; seed {seed}");
        }
        assert!(gpu.read_u32(&touched, rows).unwrap().iter().all(|&t| t == 0), "touched flags cleared");
        assert!(gpu.read_f32(&gt, field.table.len()).unwrap().iter().all(|&g| g == 0.0), "table gradient cleared");
        assert!(
            gpu.read_f32(&gd, field.density.params.len()).unwrap().iter().all(|&g| g == 0.0),
            "mlp gradient cleared"
        );
    }
    assert_eq!(gadam.step, adam.step);
}

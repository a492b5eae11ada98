//! `stylecity info`: what the device can do.

use serde_json::{json, Map, Value};

use super::{summary, Global};

pub fn run(global: &Global) -> anyhow::Result<()> {
    let ctx = global.context()?;
    let info = ctx.info();
    if global.json {
        let value = serde_json::to_value(info)?;
        if let Value::Object(mut map) = value {
            map.insert("validation".into(), json!(ctx.validation_enabled()));
            let tuning = ctx
                .tuning()
                .map(|t| json!({"file": t.path(), "choices": t.choices()}));
            map.insert("tuning".into(), json!(tuning));
            summary(global, &map);
        }
        return Ok(());
    }
    let f = &info.features;
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    eprintln!(
        "device            {} ({}, index {})",
        info.name, info.device_type, info.index
    );
    eprintln!(
        "driver            {} {}",
        info.driver_name, info.driver_info
    );
    eprintln!("api               Vulkan {}", info.api_version);
    eprintln!("subgroup size     {}", info.subgroup_size);
    eprintln!(
        "shared memory     {} KiB",
        info.max_shared_memory_bytes / 1024
    );
    eprintln!(
        "storage range     {:.0} MiB per binding",
        mib(info.max_storage_buffer_range)
    );
    eprintln!("push constants    {} B", info.max_push_constants_bytes);
    eprintln!(
        "workgroups        {} invocations, size {:?}, count {:?}",
        info.max_workgroup_invocations, info.max_workgroup_size, info.max_workgroup_count
    );
    let heaps: Vec<String> = info
        .heap_sizes_bytes
        .iter()
        .map(|&h| format!("{:.0} MiB", mib(h)))
        .collect();
    eprintln!("heaps             {}", heaps.join(", "));
    eprintln!(
        "features          fp16={} int8={} storage16={} storage8={} float_atomic_add={} timestamps={} subgroup_broadcast={} buffer_device_address={}",
        f.shader_float16, f.shader_int8, f.storage_buffer_16bit, f.storage_buffer_8bit,
        f.float32_atomic_add, f.timestamps, f.subgroup_broadcast, f.buffer_device_address
    );
    // The kernel choices measured on this device so far, each with the times it was chosen by.
    let choices = match ctx.tuning() {
        Some(t) => {
            let choices = t.choices();
            let file = t.path().display();
            eprintln!("tuning            {file} ({} choices)", choices.len());
            choices
        }
        None => {
            eprintln!("tuning            off (kernels chosen by rule)");
            Default::default()
        }
    };
    for (key, c) in &choices {
        let ms: Vec<String> = c.ms.iter().map(|(k, t)| format!("{k} {t:.1}")).collect();
        eprintln!(
            "  {key}: {} ({} ms; build {})",
            c.kernel,
            ms.join(", "),
            c.build
        );
    }
    let mut m = Map::new();
    m.insert("device".into(), json!(info.name));
    m.insert("driver".into(), json!(info.driver_name));
    m.insert("api".into(), json!(info.api_version));
    m.insert("subgroup_size".into(), json!(info.subgroup_size));
    m.insert(
        "shared_kib".into(),
        json!(info.max_shared_memory_bytes / 1024),
    );
    m.insert(
        "storage_range_mib".into(),
        json!(info.max_storage_buffer_range >> 20),
    );
    m.insert("float_atomic_add".into(), json!(f.float32_atomic_add));
    m.insert("fp16".into(), json!(f.shader_float16));
    m.insert("subgroup_broadcast".into(), json!(f.subgroup_broadcast));
    m.insert(
        "buffer_device_address".into(),
        json!(f.buffer_device_address),
    );
    m.insert("tuned_choices".into(), json!(choices.len()));
    summary(global, &m);
    Ok(())
}

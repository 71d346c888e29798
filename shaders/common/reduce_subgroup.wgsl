// Include-only prelude: workgroup sums of per-invocation arrays with subgroup operations
// (needs wgpu::Features::SUBGROUP). Same contract as shaders/common/reduce_tree.wgsl.
//
// Each subgroup sums with subgroupAdd; its first active invocation (subgroupBroadcastFirst of
// the local index, unique per subgroup) stores the subgroup's sum in its own slot, every other
// invocation stores zeros in its slot; after one barrier, invocation k < N sums column k over
// the 64 slots in a fixed order. No assumption on how invocations map to subgroups, any
// subgroup size works, and the result is deterministic for a given device. Two barriers in
// all, against seven for the tree.

var<workgroup> red_28: array<array<f32, 28>, 64>;
var<workgroup> red_42: array<array<f32, 42>, 64>;

fn wg_sum_28(lid: u32, acc: array<f32, 28>) {
    let leader = subgroupBroadcastFirst(lid);
    var s: array<f32, 28>;
    for (var k = 0u; k < 28u; k++) {
        s[k] = subgroupAdd(acc[k]);
    }
    if (lid != leader) {
        s = array<f32, 28>();
    }
    red_28[lid] = s;
    workgroupBarrier();
    if (lid < 28u) {
        var t = 0.0;
        for (var i = 0u; i < 64u; i++) {
            t += red_28[i][lid];
        }
        red_28[0][lid] = t;
    }
    workgroupBarrier();
}

fn wg_sum_42(lid: u32, acc: array<f32, 42>) {
    let leader = subgroupBroadcastFirst(lid);
    var s: array<f32, 42>;
    for (var k = 0u; k < 42u; k++) {
        s[k] = subgroupAdd(acc[k]);
    }
    if (lid != leader) {
        s = array<f32, 42>();
    }
    red_42[lid] = s;
    workgroupBarrier();
    if (lid < 42u) {
        var t = 0.0;
        for (var i = 0u; i < 64u; i++) {
            t += red_42[i][lid];
        }
        red_42[0][lid] = t;
    }
    workgroupBarrier();
}

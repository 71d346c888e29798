// Include-only prelude: workgroup sums of per-invocation arrays, portable version (a tree in
// workgroup memory, log2(64) barrier rounds). shaders/common/reduce_subgroup.wgsl has the same
// functions with subgroupAdd; a kernel composes one of the two (src/gpu/shaders.rs).
//
// Contract of wg_sum_N(lid, acc): every invocation of a 64-wide workgroup calls it in uniform
// control flow with its local index and its own array; on return red_N[0] holds the sum over
// the workgroup (identical on every invocation).

var<workgroup> red_28: array<array<f32, 28>, 64>;
var<workgroup> red_42: array<array<f32, 42>, 64>;

fn wg_sum_28(lid: u32, acc: array<f32, 28>) {
    red_28[lid] = acc;
    workgroupBarrier();
    for (var stride = 32u; stride > 0u; stride = stride / 2u) {
        if (lid < stride) {
            for (var k = 0u; k < 28u; k++) {
                red_28[lid][k] += red_28[lid + stride][k];
            }
        }
        workgroupBarrier();
    }
}

fn wg_sum_42(lid: u32, acc: array<f32, 42>) {
    red_42[lid] = acc;
    workgroupBarrier();
    for (var stride = 32u; stride > 0u; stride = stride / 2u) {
        if (lid < stride) {
            for (var k = 0u; k < 42u; k++) {
                red_42[lid][k] += red_42[lid + stride][k];
            }
        }
        workgroupBarrier();
    }
}

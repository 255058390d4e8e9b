#version 330 core
/* Normal-map geometry (docs/conventions.md section 8): no vertices to transform,
 * one triangle that covers the whole viewport, so that fragment_normal_map.glsl
 * runs once per pixel. gl_VertexID 0, 1, 2 -> NDC (-1, -1), (3, -1), (-1, 3). */

void main()
{
    vec2 corner = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    gl_Position = vec4(2.0 * corner - 1.0, 0.0, 1.0);
}

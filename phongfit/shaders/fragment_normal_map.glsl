#version 330 core
/* Normal-map geometry (docs/conventions.md section 8; phongfit/_sources.py
 * NormalMapSource): one shading point per pixel. The camera-space normal and the
 * mask, and per-pixel rho_d, rho_s and shininess maps, are float textures of the image's size read
 * with texelFetch (one texel per pixel, no filtering), row 0 = window row 0. The
 * pixel's world normal is n_x s + n_y u - n_z f, its point the view ray through
 * the pixel's centre on the plane through the target: the orthographic camera's
 * frame (s, u, f) and half extents are uniforms. L_f: the mesh shaders' Phong
 * model (phong_model.glsl). */

out vec4 colour;

#include "phong_model.glsl"

uniform sampler2D pixel_normals;   // RGB: the normal in camera coordinates; A: the mask (1 covered)
uniform vec3 eye;                  // c (unused by an orthographic e, passed for phong_L_f)
uniform vec3 view_side;            // s
uniform vec3 view_up;              // u
uniform vec3 view_forward;         // f, the view direction (unit)
uniform vec3 view_target;          // the plane's point
uniform vec2 half_extent;          // half the view volume's width and height, world units
uniform vec2 resolution;           // W, H in pixels

void main()
{
    ivec2 ij = ivec2(gl_FragCoord.xy);
    vec4 texel = texelFetch(pixel_normals, ij, 0);
    if (texel.a < 0.5)
        discard;                   // outside the mask: the background, alpha 0
    float x = (2.0 * gl_FragCoord.x / resolution.x - 1.0) * half_extent.x;  // gl_FragCoord = pixel + 0.5
    float y = (2.0 * gl_FragCoord.y / resolution.y - 1.0) * half_extent.y;
    vec3 p = view_target + x * view_side + y * view_up;
    vec3 n = texel.x * view_side + texel.y * view_up - texel.z * view_forward;
    if (textured == 0) {
        colour = vec4(phong_L_f(p, n, eye), 1.0);
    } else {  // maps: the lighting factors at the pixel's shininess, the maps' texels multiplied in
        float s = shininess_textured != 0 ? texelFetch(shininess_texture, ij, 0).r : shininess;
        vec3 A, D, S;
        phong_factors(p, n, eye, s, A, D, S);
        vec3 L_f = untextured_terms(A, D, S);
        if (diffuse != 0 && rho_d_textured != 0)
            L_f += texelFetch(rho_d_texture, ij, 0).rgb * D;
        if (specular != 0 && rho_s_textured != 0)
            L_f += texelFetch(rho_s_texture, ij, 0).rgb * S;
        colour = vec4(L_f, 1.0);
    }
}

#version 330 core
/* Gouraud shading (the seed's SHADING_DE_GOURAUD): L_f is evaluated per vertex and
 * the colour is interpolated (perspective-correct, GLSL's default). Textured: the
 * lighting factors per vertex (shininess and normal map at the vertex's uv), the
 * reflectance textures per fragment (fragment_gouraud.glsl). */

/* -- Données en entrée -- */
in vec3 position;                  // model space
in vec3 normal;                    // model space
in vec2 uv;                        // texture coordinates (textured meshes)
in vec4 tangent;                   // model-space unit tangent, handedness w (normal maps)

uniform mat4 model;                // M
uniform mat3 normal_matrix;        // inverse transpose of M's 3x3
uniform mat4 view_projection;      // gluPerspective * gluLookAt
uniform vec3 eye;                  // c: the camera position, world space

/* -- Données en sortie -- */
out vec3 colour;                   // L_f; textured: the untextured terms
out vec3 diffuseFactor;            // textured: D and S (phong_factors)
out vec3 specularFactor;
out vec2 uvFrag;

#include "phong_model.glsl"

void main()
{
    vec4 p = model * vec4(position, 1.0);
    vec3 n = safe_normalize(normal_matrix * normal);   // unit at each vertex
    if (textured == 0) {
        colour = phong_L_f(p.xyz, n, eye);
        diffuseFactor = specularFactor = vec3(0.0);
    } else {
        n = mapped_normal(n, world_tangent(model, tangent), uv);
        vec3 A, D, S;
        phong_factors(p.xyz, n, eye, shininess_at(uv), A, D, S);
        colour = untextured_terms(A, D, S);
        diffuseFactor = D;
        specularFactor = S;
    }
    uvFrag = uv;
    gl_Position = view_projection * p;
}

#version 330 core
/* Gouraud shading (the seed's SHADING_DE_GOURAUD): L_f is evaluated per vertex and
 * the colour is interpolated (perspective-correct, GLSL's default). */

/* -- Données en entrée -- */
in vec3 position;                  // model space
in vec3 normal;                    // model space

uniform mat4 model;                // M
uniform mat3 normal_matrix;        // inverse transpose of M's 3x3
uniform mat4 view_projection;      // gluPerspective * gluLookAt
uniform vec3 eye;                  // c: the camera position, world space

/* -- Données en sortie -- */
out vec3 colour;

#include "phong_model.glsl"

void main()
{
    vec4 p = model * vec4(position, 1.0);
    vec3 n = safe_normalize(normal_matrix * normal);   // unit at each vertex
    colour = phong_L_f(p.xyz, n, eye);
    gl_Position = view_projection * p;
}

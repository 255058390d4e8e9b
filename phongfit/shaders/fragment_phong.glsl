#version 330 core
/* Phong shading: L_f per pixel, with the interpolated normal made unit again. */

/* -- Données en entrée -- */
in vec4 posInWorldSpace;
in vec4 normalInWorldSpace;
in vec4 cameraPosInWorldSpace;

out vec4 colour;

#include "phong_model.glsl"

void main()
{
    vec3 n = safe_normalize(normalInWorldSpace.xyz);
    colour = vec4(phong_L_f(posInWorldSpace.xyz, n, cameraPosInWorldSpace.xyz), 1.0);
}

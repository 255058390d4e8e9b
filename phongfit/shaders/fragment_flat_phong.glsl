#version 330 core
/* Flat shading: L_f per pixel from the provoking vertex's (flat) values, i.e. once
 * per triangle. The normal is already unit (made so in the vertex shader) and is
 * not interpolated, so it is used as it is. */

/* -- Données en entrée -- */
flat in vec4 posInWorldSpace;
flat in vec4 normalInWorldSpace;
flat in vec4 cameraPosInWorldSpace;

out vec4 colour;

#include "phong_model.glsl"

void main()
{
    colour = vec4(phong_L_f(posInWorldSpace.xyz, normalInWorldSpace.xyz, cameraPosInWorldSpace.xyz), 1.0);
}

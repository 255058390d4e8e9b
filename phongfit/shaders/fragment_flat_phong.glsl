#version 330 core
/* Flat shading: L_f per pixel from the provoking vertex's (flat) values, i.e. once
 * per triangle. The normal is already unit (made so in the vertex shader) and is
 * not interpolated, so it is used as it is. Textured: shininess and normal map at the
 * provoking vertex's uv, the reflectance textures at the fragment's. */

/* -- Données en entrée -- */
flat in vec4 posInWorldSpace;
flat in vec4 normalInWorldSpace;
flat in vec4 cameraPosInWorldSpace;
flat in vec2 uvProvoking;
flat in vec4 tangentInWorldSpace;
in vec2 uvFrag;

out vec4 colour;

#include "phong_model.glsl"

void main()
{
    if (textured == 0) {
        colour = vec4(phong_L_f(posInWorldSpace.xyz, normalInWorldSpace.xyz, cameraPosInWorldSpace.xyz), 1.0);
    } else {  // the factors at the provoking vertex, the reflectances at the fragment
        vec3 n = mapped_normal(normalInWorldSpace.xyz, tangentInWorldSpace, uvProvoking);
        vec3 A, D, S;
        phong_factors(posInWorldSpace.xyz, n, cameraPosInWorldSpace.xyz, shininess_at(uvProvoking), A, D, S);
        colour = vec4(textured_terms(untextured_terms(A, D, S), uvFrag, A, D, S), 1.0);
    }
}

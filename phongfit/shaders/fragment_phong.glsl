#version 330 core
/* Phong shading: L_f per pixel, with the interpolated normal made unit again;
 * textured: the shininess, the normal map and the reflectances at the fragment. */

/* -- Données en entrée -- */
in vec4 posInWorldSpace;
in vec4 normalInWorldSpace;
in vec4 cameraPosInWorldSpace;
in vec2 uvFrag;
in vec4 tangentInWorldSpace;

out vec4 colour;

#include "phong_model.glsl"

void main()
{
    vec3 n = safe_normalize(normalInWorldSpace.xyz);
    if (textured == 0) {
        colour = vec4(phong_L_f(posInWorldSpace.xyz, n, cameraPosInWorldSpace.xyz), 1.0);
    } else {  // everything per fragment
        n = mapped_normal(n, tangentInWorldSpace, uvFrag);
        vec3 A, D, S;
        phong_factors(posInWorldSpace.xyz, n, cameraPosInWorldSpace.xyz, shininess_at(uvFrag), A, D, S);
        colour = vec4(textured_terms(untextured_terms(A, D, S), uvFrag, A, D, S), 1.0);
    }
}

#version 330 core
/* Gouraud shading: the interpolated vertex colour; alpha 1 = covered. Textured: the
 * reflectance textures sampled here and multiplied into the interpolated factors. */

/* -- Données en entrée -- */
in vec3 colour;
in vec3 diffuseFactor;
in vec3 specularFactor;
in vec2 uvFrag;

out vec4 L_f;

#include "phong_model.glsl"

void main()
{
    if (textured == 0) {
        L_f = vec4(colour, 1.0);
    } else {
        L_f = vec4(textured_terms(colour, uvFrag, ambient_factor(), diffuseFactor, specularFactor), 1.0);
    }
}

#version 330 core
/* Gouraud shading: the interpolated vertex colour; alpha 1 = covered. */

/* -- Données en entrée -- */
in vec3 colour;

out vec4 L_f;

void main()
{
    L_f = vec4(colour, 1.0);
}

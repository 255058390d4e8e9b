#version 330 core
/* Flat shading (the seed's SHADING_DE_PHONG_FLAT): the `flat` qualifier on position, normal
 * and camera position, so every pixel takes the provoking vertex's values. */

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
flat out vec4 posInWorldSpace;           // point p (position) dans le repère monde
flat out vec4 normalInWorldSpace;        // normales dans le repère monde (unitaires)
flat out vec4 cameraPosInWorldSpace;     // caméra dans le repère monde
flat out vec2 uvProvoking;               // the provoking vertex's uv: shininess, normal map
flat out vec4 tangentInWorldSpace;       // the provoking vertex's tangent (unit), w
out vec2 uvFrag;                         // interpolated: the reflectance textures

void main()
{
    posInWorldSpace = model * vec4(position, 1.0);
    vec3 n = normal_matrix * normal;
    float q = dot(n, n);
    normalInWorldSpace = vec4(q > 0.0 ? n * (1.0 / sqrt(q)) : vec3(0.0), 0.0);
    cameraPosInWorldSpace = vec4(eye, 1.0);
    uvProvoking = uvFrag = uv;
    vec3 t = mat3(model) * tangent.xyz;
    float qt = dot(t, t);
    tangentInWorldSpace = vec4(qt > 0.0 ? t * (1.0 / sqrt(qt)) : vec3(0.0), tangent.w);
    gl_Position = view_projection * posInWorldSpace;
}

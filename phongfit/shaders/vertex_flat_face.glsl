#version 330 core
/* Face-normal flat shading ("flat_face"): world positions and the camera for
 * geometry_flat_face.glsl, which computes the face normal. */

/* -- Données en entrée -- */
in vec3 position;                  // model space
in vec2 uv;                        // texture coordinates (textured meshes)

uniform mat4 model;                // M
uniform mat4 view_projection;      // gluPerspective * gluLookAt
uniform vec3 eye;                  // c: the camera position, world space

/* -- Données en sortie -- */
out vec4 vertexPosInWorldSpace;
out vec4 vertexCameraPosInWorldSpace;
out vec2 vertexUV;

void main()
{
    vertexPosInWorldSpace = model * vec4(position, 1.0);
    vertexCameraPosInWorldSpace = vec4(eye, 1.0);
    vertexUV = uv;
    gl_Position = view_projection * vertexPosInWorldSpace;
}

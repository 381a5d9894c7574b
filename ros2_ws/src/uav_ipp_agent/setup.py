from glob import glob

from setuptools import find_packages, setup

package_name = 'uav_ipp_agent'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['policies/*.pt', 'policies/*.md']},  # the shipped default policy
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='uav-ipp maintainers',
    maintainer_email='maintainers@uav-ipp.dev',
    description=' '.join(open('package.xml').read().split('<description>')[1].split('</description>')[0].split()),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'check_mission = uav_ipp_agent.mission_cli:main',
            'agent_node = uav_ipp_agent.agent_node:main',
        ],
    },
)
